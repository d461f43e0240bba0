"""Sigma-modification parameter update law (paper eq. 18; SPEC §7).

    theta^' = Gamma Y^T nu' - L theta^
"""

from __future__ import annotations

from .dynamics import regressor_transpose_apply


def adaptation_terms(Gamma, L, rows, nu, theta_hat):
    """``theta^'`` (7 components) from the sparse regressor ``rows`` and ``nu'``; ``Gamma``
    and ``L`` are (7, 7) arrays or nested 7-tuples of their entries."""
    ytn = regressor_transpose_apply(*rows, nu[0], nu[1])
    return [sum(Gamma[i][j] * ytn[j] - L[i][j] * theta_hat[j] for j in range(7))
            for i in range(7)]
