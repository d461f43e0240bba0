"""The planar n-link arm's dynamics in component form (docs/model.md §2, §14): the link sums
(:class:`Moments`), ``H``, ``C``, ``g``, the energies, the forward dynamics (an unrolled
``L D L^T`` solve), the regressor ``Y`` (Property 3.2) and joint friction; linear in ``theta``
with the known lengths ``l`` and gravity ``g`` (the package docstring derives them)."""

from __future__ import annotations

from typing import NamedTuple

import jax.numpy as jnp

from ..dynamics import FRICTION_SCALE
from .kinematics import ArmTrig, cumulative, differences, relative, reverse_cumulative

class Moments(NamedTuple):
    """Link sums of ``theta`` (module docstring): ``diag[a] = D_a = theta_a1 + l_a² mbar_a``
    (kg m²), ``mu[a] = theta_a2 + l_a mbar_a`` (kg m), n-tuples."""

    diag: tuple
    mu: tuple


def moments(th, l) -> Moments:
    """:class:`Moments` of ``theta`` components ``th`` (3n) and lengths ``l`` (n)."""
    n = len(l)
    diag, mu = [None] * n, [None] * n
    diag[n - 1], mu[n - 1] = th[3 * n - 3], th[3 * n - 2]
    mbar = th[3 * n - 1]
    for k in range(n - 2, -1, -1):
        diag[k] = th[3 * k] + l[k] * l[k] * mbar
        mu[k] = th[3 * k + 1] + l[k] * mbar
        mbar = mbar + th[3 * k + 2]
    return Moments(tuple(diag), tuple(mu))


def _coupling(mo: Moments, l, a, b):
    """``K_ab = l_min(a,b) mu_max(a,b)`` (a != b)."""
    return l[a] * mo.mu[b] if a < b else l[b] * mo.mu[a]


def _congruence(A):
    """``S^T A S`` of a nested n×n tuple (double reverse cumulative sum)."""
    n = len(A)
    rows = [reverse_cumulative(A[a]) for a in range(n)]                 # (A S)[a][j]
    cols = [reverse_cumulative([rows[a][j] for a in range(n)]) for j in range(n)]
    return tuple(tuple(cols[j][i] for j in range(n)) for i in range(n))


def absolute_inertia_terms(th, l, tr: ArmTrig, mo: Moments | None = None):
    """``M`` (nested n×n tuple, kg m²): kinetic energy ``½ Omega^T M Omega`` in the absolute
    rates; symmetric (the same array at ``[a][b]`` and ``[b][a]``)."""
    mo = moments(th, l) if mo is None else mo
    n = len(l)
    M = [[None] * n for _ in range(n)]
    for a in range(n):
        M[a][a] = mo.diag[a]
        for b in range(a + 1, n):
            M[a][b] = M[b][a] = _coupling(mo, l, a, b) * relative(tr, a, b)[0]
    return tuple(tuple(r) for r in M)


def inertia_terms(th, l, tr: ArmTrig, mo: Moments | None = None):
    """``H(q) = S^T M S`` (nested n×n tuple, kg m²; symmetric: entries ``[i][j]`` for
    ``i > j`` are those of ``[j][i]``)."""
    H = _congruence(absolute_inertia_terms(th, l, tr, mo))
    n = len(l)
    return tuple(tuple(H[min(i, j)][max(i, j)] for j in range(n)) for i in range(n))


def _abs_apply(th, l, tr, mo, y):
    """``M y`` for an n-tuple ``y`` of absolute-angle quantities."""
    n = len(l)
    out = []
    for a in range(n):
        acc = mo.diag[a] * y[a]
        for b in range(n):
            if b != a:
                acc = acc + _coupling(mo, l, a, b) * relative(tr, a, b)[0] * y[b]
        out.append(acc)
    return out


def inertia_apply_terms(th, l, tr: ArmTrig, x, mo: Moments | None = None):
    """``H(q) x`` (n-tuple) for an n-tuple ``x`` of joint quantities (e.g. ``q_a``)."""
    mo = moments(th, l) if mo is None else mo
    return reverse_cumulative(_abs_apply(th, l, tr, mo, cumulative(x)))


def _abs_coriolis(th, l, tr, mo, Om, u):
    """``C_phi(Omega) u``: ``sum_{j != k} K_kj sin(phi_k - phi_j) Omega_j u_j``."""
    n = len(l)
    out = []
    for k in range(n):
        acc = None
        for j in range(n):
            if j != k:
                t = _coupling(mo, l, k, j) * relative(tr, k, j)[1] * (Om[j] * u[j])
                acc = t if acc is None else acc + t
        out.append(acc)
    return out


def coriolis_terms(th, l, tr: ArmTrig, dq, mo: Moments | None = None):
    """``C(q, q')`` in Christoffel form (nested n×n tuple, kg m²/s); ``dq`` n-tuple (rad/s)."""
    mo = moments(th, l) if mo is None else mo
    n = len(l)
    Om = cumulative(dq)
    zero = 0.0 * Om[0]
    Cp = [[zero if j == k else _coupling(mo, l, k, j) * relative(tr, k, j)[1] * Om[j]
           for j in range(n)] for k in range(n)]
    return _congruence(Cp)


def coriolis_apply_terms(th, l, tr: ArmTrig, dq, v, mo: Moments | None = None):
    """``C(q, q') v`` (n-tuple, N m) for n-tuples ``dq`` (measured rates, rad/s) and ``v``
    (e.g. ``q_r'``)."""
    mo = moments(th, l) if mo is None else mo
    return reverse_cumulative(_abs_coriolis(th, l, tr, mo, cumulative(dq), cumulative(v)))


def gravity_terms(th, l, g, tr: ArmTrig, mo: Moments | None = None):
    """``g(q) = dU/dq`` (n-tuple, N m): ``g_i = g sum_{k>=i} mu_k sin phi_k``."""
    mo = moments(th, l) if mo is None else mo
    return reverse_cumulative([g * mo.mu[k] * tr.s[k] for k in range(len(l))])


def potential_energy_terms(th, l, g, tr: ArmTrig, mo: Moments | None = None):
    """``U = sum_i m_i g y_ci = -g sum_a mu_a cos phi_a`` (J; zero at the height of joint 1)."""
    mo = moments(th, l) if mo is None else mo
    return -g * sum(mo.mu[a] * tr.c[a] for a in range(len(l)))


def kinetic_energy_terms(th, l, tr: ArmTrig, dq, mo: Moments | None = None):
    """``T = ½ q'^T H q' = ½ Omega^T M Omega`` (J)."""
    mo = moments(th, l) if mo is None else mo
    Om = cumulative(dq)
    MOm = _abs_apply(th, l, tr, mo, Om)
    return 0.5 * sum(Om[a] * MOm[a] for a in range(len(l)))


def dynamics_terms(th, l, g, tr: ArmTrig, dq, qa, qb, mo: Moments | None = None):
    """``H(q) q_a + C(q, q') q_b + g(q)`` (n-tuple, N m) without forming a matrix: equals
    ``Y(q, q', q_a, q_b) theta`` (Property 3.2); with ``q_a = q_r''``, ``q_b = q_r'`` it is
    the feed-forward of eq. (15)."""
    mo = moments(th, l) if mo is None else mo
    A, B, Om = cumulative(qa), cumulative(qb), cumulative(dq)
    MA = _abs_apply(th, l, tr, mo, A)
    CB = _abs_coriolis(th, l, tr, mo, Om, B)
    return reverse_cumulative([MA[k] + CB[k] + g * mo.mu[k] * tr.s[k] for k in range(len(l))])


def solve_spd_terms(A, b):
    """``A^-1 b`` for a symmetric positive definite nested n×n tuple ``A`` (only ``A[i][j]``
    with ``i >= j`` is read) and an n-tuple ``b``: unrolled ``L D L^T`` (no square roots)."""
    n = len(b)
    L = [[None] * n for _ in range(n)]
    dinv = [None] * n
    d = [None] * n
    for j in range(n):
        dj = A[j][j]
        for k in range(j):
            dj = dj - L[j][k] * L[j][k] * d[k]
        d[j], dinv[j] = dj, 1.0 / dj
        for i in range(j + 1, n):
            a = A[i][j]
            for k in range(j):
                a = a - L[i][k] * L[j][k] * d[k]
            L[i][j] = a * dinv[j]
    y = [None] * n
    for i in range(n):
        y[i] = b[i]
        for k in range(i):
            y[i] = y[i] - L[i][k] * y[k]
    x = [None] * n
    for i in range(n - 1, -1, -1):
        x[i] = y[i] * dinv[i]
        for k in range(i + 1, n):
            x[i] = x[i] - L[k][i] * x[k]
    return tuple(x)


def forward_dynamics_terms(th, l, g, tr: ArmTrig, dq, tau, mo: Moments | None = None):
    """``q'' = H^-1 (tau - C q' - g)`` (eq. 2; n-tuple, rad/s²) from n-tuples ``dq`` (rad/s)
    and ``tau`` (N m). Solved in the absolute angles: ``M phi'' = S^-T tau - C_phi Omega -
    g_phi`` (``(S^-T tau)_k = tau_k - tau_{k+1}``), then ``q'' = S^-1 phi''``."""
    mo = moments(th, l) if mo is None else mo
    n = len(l)
    Om = cumulative(dq)
    cor = _abs_coriolis(th, l, tr, mo, Om, Om)
    rhs = []
    for k in range(n):
        t = tau[k] - tau[k + 1] if k + 1 < n else tau[k]
        t = t - g * mo.mu[k] * tr.s[k]
        rhs.append(t - cor[k] if cor[k] is not None else t)
    ddphi = solve_spd_terms(absolute_inertia_terms(th, l, tr, mo), rhs)
    return differences(ddphi)


def regressor_terms(l, g, tr: ArmTrig, dq, qa, qb):
    """Rows of ``Y(q, q', q_a, q_b)`` with ``Y theta = H q_a + C(q, q') q_b + g`` (Property
    3.2, eq. 4; docs/model.md §14): an n-tuple of rows, each a 3n-tuple whose structural
    zeros are ``None`` (row ``i`` only has the columns of links ``j >= i``; column
    ``theta_13 = m_1`` is ``None`` in every row). Only the known ``l`` and ``g`` are used.

    In the absolute angles (``A = S q_a``, ``B = S q_b``, ``Omega = S q'``,
    ``E_kj = cos(phi_k - phi_j) A_j + sin(phi_k - phi_j) Omega_j B_j``,
    ``G_k = g sin phi_k + sum_{j<k} l_j E_kj``) row k has ``A_k`` at ``theta_k1``, ``G_k`` at
    ``theta_k2`` and, for links ``i > k``, ``l_k E_ki`` at ``theta_i2`` and
    ``l_k (l_k A_k + G_k + sum_{k<j<i} l_j E_kj)`` at ``theta_i3``; ``Y = S^T Y_phi``."""
    n = len(l)
    A, B, Om = cumulative(qa), cumulative(qb), cumulative(dq)

    def E(k, j):
        c, s = relative(tr, k, j)
        return c * A[j] + s * (Om[j] * B[j])

    rows = []
    for k in range(n):
        row = [None] * (3 * n)
        G = g * tr.s[k]
        for j in range(k):
            G = G + l[j] * E(k, j)
        row[3 * k], row[3 * k + 1] = A[k], G
        base = l[k] * A[k] + G
        for i in range(k + 1, n):
            e = l[k] * E(k, i)
            row[3 * i + 1] = e
            row[3 * i + 2] = l[k] * base
            base = base + l[i] * E(k, i)
        rows.append(row)
    out = [None] * n                                                   # Y = S^T Y_phi
    acc = [None] * (3 * n)
    for k in range(n - 1, -1, -1):
        acc = [a if b is None else (b if a is None else a + b) for a, b in zip(acc, rows[k])]
        out[k] = tuple(acc)
    return tuple(out)


def regressor_apply(rows, th):
    """``Y theta`` (n-tuple) for the rows of :func:`regressor_terms` and 3n components."""
    out = []
    for row in rows:
        acc = None
        for y, t in zip(row, th):
            if y is not None:
                acc = y * t if acc is None else acc + y * t
        out.append(acc)
    return tuple(out)


def regressor_transpose_apply(rows, v):
    """``Y^T v`` (3n-tuple) for the rows of :func:`regressor_terms` and an n-tuple ``v``
    (the adaptation law's ``Y^T nu'``); structural-zero columns give zeros."""
    out = [None] * len(rows[0])
    for row, vi in zip(rows, v):
        for c, y in enumerate(row):
            if y is not None:
                out[c] = y * vi if out[c] is None else out[c] + y * vi
    zero = jnp.zeros_like(v[0])
    return tuple(zero if o is None else o for o in out)


def friction_terms(Fv, Fc, dq):
    """Joint friction torques ``F_v q' + F_c tanh(q' / 0.01)`` (n-tuple, N m)."""
    return tuple(Fv[i] * dq[i] + Fc[i] * jnp.tanh(dq[i] / FRICTION_SCALE)
                 for i in range(len(dq)))
