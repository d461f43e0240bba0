"""Failure codes of a run: a bit mask in ``Metrics.status``, one :class:`Status` member per
reason, each with its message (as diffrax's ``RESULTS``). Failures are values under ``jit``:
a batch reports which runs failed and why instead of raising inside traced code."""

from __future__ import annotations

import enum
import functools

import jax
import jax.numpy as jnp
import numpy as np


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


ALL = functools.reduce(lambda a, b: a | b, Status)  # every defined bit


def describe_status(code: int) -> str:
    """Human-readable reasons for one run's status bit mask (``"ok"`` for 0): an integer
    (Python, NumPy or a 0-d array) in ``[0, 31]`` made of :class:`Status` bits; anything else
    raises :class:`~jaxvs.errors.StatusError`. For a batch, describe each run:
    ``[describe_status(s) for s in metrics.status]``."""
    from ..errors import StatusError

    a = np.asarray(code)
    if a.ndim:
        raise StatusError(f"describe_status takes one run's status code, got an array of "
                          f"shape {a.shape}; for a batch: [describe_status(s) for s in status]")
    if a.dtype.kind not in "iu" or isinstance(code, (bool, np.bool_)):
        raise StatusError(f"a status code is an integer (a jaxvs.Status bit mask), got "
                          f"{type(code).__name__} {code!r}")
    code = int(a)
    if code < 0 or code & ~int(ALL):
        raise StatusError(f"status code {code} is not a jaxvs.Status bit mask: valid codes lie "
                          f"in [0, {int(ALL)}], made of "
                          + ", ".join(f"{s.name}={int(s)}" for s in Status))
    if code == 0:
        return "ok"
    return "; ".join(s.message for s in Status if code & s)


def all_finite(tree):
    """Whether every leaf of ``tree`` is finite, every entry of a leaf with a shape (a law's
    state of vectors, ``jaxvs.Controller``) reduced (the test behind ``Status.NONFINITE``)."""
    return functools.reduce(jnp.logical_and,
                            [jnp.all(jnp.isfinite(a)) for a in jax.tree_util.tree_leaves(tree)])
