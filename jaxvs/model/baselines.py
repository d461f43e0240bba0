"""The controllers the paper's law is compared with (docs/model.md §12), as functions of a
scenario: each returns the scenario with its law replaced by an instance of the controller
interface (:class:`~jaxvs.Controller`), so they compose with
:func:`jaxvs.realistic_scenario`-style presets and with any uncertainty model (apply them to
the base scenario, or to each sampled batch).

Three are the paper's law (:class:`~jaxvs.AdaptiveLaw`) with other gains (array leaves, so
they batch with it in one compiled call); ``ibvs`` is another law (:class:`~jaxvs.IBVS`), one
compile. Each keeps the scenario's ``Lambda``, ``K`` and ``theta_hat0``.
"""

from __future__ import annotations

import numpy as np

from ..control.ibvs import IBVS
from ..control.paper import AdaptiveLaw


def _paper_law(sc) -> AdaptiveLaw:
    law = sc.controller
    if not isinstance(law, AdaptiveLaw):
        from ..errors import ScenarioError
        raise ScenarioError(f"the comparison laws are built from the paper's law "
                            f"(jaxvs.AdaptiveLaw) of the scenario, got controller "
                            f"{type(law).__name__}")
    return law


def adaptive(sc):
    """The paper's adaptive law (eq. 12–18), unchanged."""
    return sc


def known_dynamics(sc):
    """The exact-model law the paper builds on: ``theta^(0) = theta`` (the true plant),
    ``Gamma = 0``, ``L = 0``."""
    theta = np.asarray(sc.plant.theta(), np.float64)
    law = _no_adaptation(_paper_law(sc)).replace(theta_hat0=theta)
    return sc.replace(controller=law)


def fixed_model(sc):
    """A fixed wrong model: ``Gamma = 0``, ``L = 0`` with ``theta^(0)`` as given."""
    return sc.replace(controller=_no_adaptation(_paper_law(sc)))


def no_sigma_modification(sc):
    """Adaptation without the sigma-modification: ``L = 0``."""
    law = _paper_law(sc)
    return sc.replace(controller=law.replace(L=np.zeros_like(np.asarray(law.L, np.float64))))


def ibvs(sc):
    """Kinematic image-based visual servoing with a joint velocity loop and gravity
    compensation from the controller's model, ``tau = K (qr' - q') + g(q; theta^(0))``
    (:class:`~jaxvs.IBVS` with the scenario's ``Lambda``, ``K``, ``theta_hat0``)."""
    law = _paper_law(sc)
    return sc.replace(controller=IBVS(Lambda=law.Lambda, K=law.K, theta_hat0=law.theta_hat0))


def _no_adaptation(law):
    z = lambda a: np.zeros_like(np.asarray(a, np.float64))  # noqa: E731
    return law.replace(Gamma=z(law.Gamma), L=z(law.L))


CONTROLLER_PRESETS = {"adaptive": adaptive, "known_dynamics": known_dynamics,
                      "fixed_model": fixed_model, "no_sigma_mod": no_sigma_modification,
                      "ibvs": ibvs}
