"""Actuator limits (docs/model.md §11): the applied torque is ``clip(tau, -tau_max, tau_max)``;
the adaptation law sees the commanded torque's terms unchanged. ``jnp.clip`` passes the true
(zero) gradient where it saturates."""

from __future__ import annotations
from jax.typing import ArrayLike

import jax.numpy as jnp

from .._pytree import array_field, pytree_dataclass


@pytree_dataclass
class Actuator:
    """``tau_max`` (n,) N m per joint (default +inf: no limit; (2,) for the paper's arm)."""

    tau_max: ArrayLike = array_field((float("inf"), float("inf")))

    SHAPES = {"tau_max": ("n",)}
    RULES = {"tau_max": "positive"}
    INFINITE = ("tau_max",)  # +inf: no limit


def saturate_terms(tau_max, tau):
    """The applied torques (a pair, or an n-tuple): each joint clipped to
    ``[-tau_max_i, tau_max_i]``."""
    return tuple(jnp.clip(tau[i], -tau_max[i], tau_max[i]) for i in range(len(tau)))
