"""Failure codes of a run: a bit mask in ``Metrics.status``, one :class:`Status` member per
reason, each with its message (as diffrax's ``RESULTS``). Failures are values under ``jit``:
a batch reports which runs failed and why instead of raising inside traced code."""

from __future__ import annotations

import enum
import functools

import jax
import jax.numpy as jnp


class Status(enum.IntFlag):
    """Reasons a run stopped (bit flags; 0 = ok). ``Status.X.message`` is the text."""

    NONFINITE = 1
    OVERSPEED = 2
    SINGULAR = 4
    INVALID_INPUT = 8
    OUT_OF_VIEW = 16

    @property
    def message(self) -> str:
        return _MESSAGES[self]


_MESSAGES = {
    Status.NONFINITE: "non-finite state",
    Status.OVERSPEED: "joint speed above max_joint_speed",
    Status.SINGULAR: "image Jacobian near singular",
    Status.INVALID_INPUT: "invalid input (a traced scenario value outside its valid range)",
    Status.OUT_OF_VIEW: "object out of the camera's view",
}


def describe_status(code: int) -> str:
    """Human-readable reasons for a status bit mask (``"ok"`` for 0)."""
    code = int(code)
    if code == 0:
        return "ok"
    return "; ".join(s.message for s in Status if code & s)


def all_finite(tree):
    """Whether every leaf of ``tree`` is finite, elementwise over the leaves' common shape
    (the test behind ``Status.NONFINITE``)."""
    return functools.reduce(jnp.logical_and,
                            [jnp.isfinite(a) for a in jax.tree_util.tree_leaves(tree)])
