"""Kinematic image-based visual servoing with a joint velocity loop and gravity compensation
from the controller's model (docs/model.md §12): the classic approach that ignores the
dynamics, against which the paper's introduction argues at high speed.

    tau = K (qr' - q') + g(q; theta^0)

with ``qr'`` of eq. (14)–(16) and no ``qr''`` feed-forward, no adaptation (no state).
"""

from __future__ import annotations
from jax.typing import ArrayLike

import dataclasses

import jax.numpy as jnp
import numpy as np

from .._pytree import array_field, pairs, pytree_dataclass
from .interface import Controller, Observation, Reading
from .paper import _default_theta_hat0
from .reference import reference_rates


@pytree_dataclass
class IBVS(Controller):
    """``Lambda`` (2, 2) 1/s and ``K`` (n, n) positive definite; ``theta_hat0`` (p,) the
    controller's fixed model for the gravity compensation (as :class:`~jaxvs.AdaptiveLaw`'s
    initial estimate)."""

    Lambda: ArrayLike = array_field(15.0 * np.eye(2))
    K: ArrayLike = array_field(100.0 * np.eye(2))
    theta_hat0: ArrayLike = dataclasses.field(default_factory=_default_theta_hat0)

    SHAPES = {"Lambda": (2, 2), "K": ("n", "n"), "theta_hat0": ("p",)}
    RULES = {"Lambda": "posdef", "K": "posdef"}

    def torque(self, obs: Observation, state):
        dqr, _ = reference_rates(obs, self.Lambda)
        return jnp.asarray(self.K) @ (dqr - obs.dq) + obs.gravity(self.theta_hat0)

    def estimate(self, state):
        return jnp.asarray(self.theta_hat0)

    def loop_form(self, arm):
        return self.replace(Lambda=arm.gain_form("Lambda", self.Lambda),
                            K=arm.gain_form("K", self.K),
                            theta_hat0=pairs(jnp.asarray(self.theta_hat0)))

    def init_terms(self, rd: Reading):
        return ()

    def step_terms(self, rd: Reading, state, held: bool = False):
        arm = rd.arm
        dqr, _, det = arm.reference(self.Lambda, rd.kc, rd.tr, rd.q, rd.dq, rd.xi, rd.e,
                                    rd.dxi_o, rd.ddxi_o, rd.v_hat, rd.dv_hat, rd.n_points > 0)
        tau, _ = arm.ibvs_torque(self.K, rd.tr, rd.dq, dqr, self.theta_hat0)
        return tau, (), det

    def held_rate_terms(self, drive, state, arm):
        return ()

    def estimate_terms(self, state):
        th = self.theta_hat0
        return jnp.stack(jnp.broadcast_arrays(*th), -1) if isinstance(th, tuple) else th
