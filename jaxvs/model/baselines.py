"""The controllers the paper's law is compared with (docs/model.md §12), as functions of a
scenario: they compose with :func:`jaxvs.realistic_scenario`-style presets and with any
uncertainty model (apply them to the base scenario, or to each sampled batch).

Three are parameter presets of the paper's law (array leaves, so they batch with it in one
compiled call); ``ibvs`` is a different law (static ``Scenario.controller``), one compile.
"""

from __future__ import annotations

import numpy as np

from .dynamics import theta_from_plant


def adaptive(sc):
    """The paper's adaptive law (eq. 12–18), unchanged."""
    return sc


def known_dynamics(sc):
    """The exact-model law the paper builds on: ``theta^(0) = theta`` (the true plant),
    ``Gamma = 0``, ``L = 0``."""
    theta = np.asarray(theta_from_plant(sc.plant), np.float64)
    return _no_adaptation(sc).replace(theta_hat0=theta)


def fixed_model(sc):
    """A fixed wrong model: ``Gamma = 0``, ``L = 0`` with ``theta^(0)`` as given."""
    return _no_adaptation(sc)


def no_sigma_modification(sc):
    """Adaptation without the sigma-modification: ``L = 0``."""
    return sc.replace(gains=sc.gains.replace(L=np.zeros_like(np.asarray(sc.gains.L))))


def ibvs(sc):
    """Kinematic image-based visual servoing with a joint velocity loop and gravity
    compensation from the controller's model, ``tau = K (qr' - q') + g(q; theta^(0))``."""
    return _no_adaptation(sc).replace(controller="ibvs")


def _no_adaptation(sc):
    z = lambda a: np.zeros_like(np.asarray(a, np.float64))  # noqa: E731
    return sc.replace(gains=sc.gains.replace(Gamma=z(sc.gains.Gamma), L=z(sc.gains.L)))


CONTROLLER_PRESETS = {"adaptive": adaptive, "known_dynamics": known_dynamics,
                      "fixed_model": fixed_model, "no_sigma_mod": no_sigma_modification,
                      "ibvs": ibvs}
