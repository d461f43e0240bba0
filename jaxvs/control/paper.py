"""The paper's law as a :class:`~jaxvs.Controller` (eq. 12–18; docs/model.md §6–§7, §10).

    tau     = K nu' + Y(q, q', qr'', qr') theta^                            (eq. 15)
    theta^' = Gamma Y^T nu' - L theta^                                      (eq. 18)

with ``qr'``, ``qr''`` of eq. (14)–(17) (:func:`jaxvs.control.reference_rates`) and ``nu' =
qr' - q'``. Its state is the parameter estimate, :class:`AdaptiveState`. The comparison laws
of docs/model.md §12 are instances of it with other gains (:mod:`jaxvs.baselines`).

The methods the harness calls (``*_terms``) are the scalar-form stages of
:class:`~jaxvs.model.robot.ArmModel` (a speed device of the shipped law: the loop's program is
the one the paper's equations give component by component); :meth:`AdaptiveLaw.torque` and
:meth:`AdaptiveLaw.derivative` are the same law in arrays, for reading and for tests.
"""

from __future__ import annotations
from jax import Array
from jax.typing import ArrayLike

import dataclasses

import jax.numpy as jnp
import numpy as np

from .._pytree import array_field, pairs, pytree_dataclass
from ..model.dynamics import Plant, theta_components
from .interface import Controller, Observation, Reading
from .reference import reference_rates


def _default_theta_hat0():
    # [chosen] all seven parameters 40 % low (the paper: "uncertainties of about 40 %").
    return 0.6 * np.array(theta_components(Plant()), dtype=np.float64)


@pytree_dataclass
class AdaptiveState:
    """The adaptive law's state: ``theta_hat`` (p,), the parameter estimate (7 for the
    paper's arm, 3n for a planar arm). In the loop, a p-tuple of components."""

    theta_hat: Array

    def stacked(self) -> "AdaptiveState":
        """The vector view: ``theta_hat`` one array ``(..., p)`` (the loop holds it as a
        p-tuple of components; :meth:`jaxvs.State.stacked`)."""
        th = self.theta_hat
        if isinstance(th, tuple):
            th = jnp.stack(jnp.broadcast_arrays(*th), -1)
        return AdaptiveState(th)

    def unstacked(self) -> "AdaptiveState":
        """The component view (inverse of :meth:`stacked`; :meth:`jaxvs.State.unstacked`)."""
        th = self.theta_hat
        return AdaptiveState(th if isinstance(th, tuple) else pairs(th))


@pytree_dataclass
class AdaptiveLaw(Controller):
    """The paper's adaptive impedance law with sigma-modification (docs/model.md §6–§7).

    ``Lambda`` (2, 2) 1/s and ``K`` (n, n) N m s/rad positive definite (paper: ``15 I``,
    ``100 I``); ``Gamma`` (p, p) positive semidefinite and ``L`` (p, p) 1/s positive
    semidefinite (``0.9 I``, ``0.00025 I``; ``Gamma = 0`` and ``L = 0``: no adaptation);
    ``theta_hat0`` (p,) the initial estimate **[chosen: 0.6 theta, all 40 % low]**. ``p`` is
    7 for the paper's arm and 3n for a planar arm (docs/model.md §14).
    """

    Lambda: ArrayLike = array_field(15.0 * np.eye(2))
    K: ArrayLike = array_field(100.0 * np.eye(2))
    Gamma: ArrayLike = array_field(0.9 * np.eye(7))
    L: ArrayLike = array_field(0.00025 * np.eye(7))
    theta_hat0: ArrayLike = dataclasses.field(default_factory=_default_theta_hat0)

    SHAPES = {"Lambda": (2, 2), "K": ("n", "n"), "Gamma": ("p", "p"), "L": ("p", "p"),
              "theta_hat0": ("p",)}
    # value rules (jaxvs.sim.validation); Gamma = 0, L = 0: no adaptation (jaxvs.baselines)
    RULES = {"Lambda": "posdef", "K": "posdef", "Gamma": "psd", "L": "psd"}

    # --- the law in arrays ----------------------------------------------------------------
    def init(self, obs: Observation):
        return AdaptiveState(theta_hat=jnp.asarray(self.theta_hat0))

    def torque(self, obs: Observation, state: AdaptiveState):
        dqr, ddqr = reference_rates(obs, self.Lambda)
        Y = obs.regressor(ddqr, dqr)
        return jnp.asarray(self.K) @ (dqr - obs.dq) + Y @ state.theta_hat

    def derivative(self, obs: Observation, state: AdaptiveState):
        dqr, ddqr = reference_rates(obs, self.Lambda)
        Y = obs.regressor(ddqr, dqr)
        return AdaptiveState(jnp.asarray(self.Gamma) @ (Y.T @ (dqr - obs.dq))
                             - jnp.asarray(self.L) @ state.theta_hat)

    def drift(self, state: AdaptiveState):
        return AdaptiveState(-jnp.asarray(self.L) @ state.theta_hat)

    def estimate(self, state: AdaptiveState):
        return state.theta_hat

    # --- the harness's side: the scalar-form stages (module docstring) --------------------
    def loop_form(self, arm):
        return self.replace(Lambda=arm.gain_form("Lambda", self.Lambda),
                            K=arm.gain_form("K", self.K),
                            Gamma=arm.gain_form("Gamma", self.Gamma),
                            L=arm.gain_form("L", self.L),
                            theta_hat0=pairs(jnp.asarray(self.theta_hat0)))

    def init_terms(self, rd: Reading):
        return AdaptiveState(theta_hat=tuple(self.theta_hat0))

    def step_terms(self, rd: Reading, state: AdaptiveState, held: bool = False):
        arm, th_hat = rd.arm, state.theta_hat
        dqr, ddqr, det = arm.reference(self.Lambda, rd.kc, rd.tr, rd.q, rd.dq, rd.xi, rd.e,
                                       rd.dxi_o, rd.ddxi_o, rd.v_hat, rd.dv_hat,
                                       rd.n_points > 0)
        tau, nu, rows = arm.adaptive_torque(self.K, rd.tr, rd.dq, dqr, ddqr, th_hat)
        if held:  # the adaptation input Gamma Y^T nu' alone (docs/model.md §11)
            return tau, AdaptiveState(tuple(arm.adaptation_input(self.Gamma, rows, nu))), det
        return tau, AdaptiveState(tuple(arm.adaptation(self.Gamma, self.L, rows, nu,
                                                       th_hat))), det

    def held_rate_terms(self, drive, state, arm):
        leak = arm.leakage(self.L, state.theta_hat)
        return AdaptiveState(tuple(a - b for a, b in zip(drive.theta_hat, leak)))

    def state_view(self, state):
        return state.stacked()

    def state_terms(self, state):
        return state.unstacked()

    def estimate_terms(self, state):
        return self.state_view(state).theta_hat
