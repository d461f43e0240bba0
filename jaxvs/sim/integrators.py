"""Fixed-step integrators over pytrees (docs/model.md §8: classical RK4 by default).

Each takes ``f(x, t) -> (dx, aux)`` with ``dx`` of the same tree structure as ``x`` and
returns ``(x_next, aux)``, where ``aux`` is the auxiliary output of the first stage (the
observation at the start of the step). As MJX's ``rungekutta4``, they map over the tree.
"""

from __future__ import annotations

import enum

import jax


def _axpy(a, xs, ys):
    return jax.tree_util.tree_map(lambda x, y: x + a * y, xs, ys)


def rk4(f, x, t, dt):
    """One classical 4th-order Runge–Kutta step."""
    k1, aux = f(x, t)
    k2, _ = f(_axpy(0.5 * dt, x, k1), t + 0.5 * dt)
    k3, _ = f(_axpy(0.5 * dt, x, k2), t + 0.5 * dt)
    k4, _ = f(_axpy(dt, x, k3), t + dt)
    w = dt / 6.0
    return jax.tree_util.tree_map(lambda xi, a, b, c, d: xi + w * (a + 2.0 * (b + c) + d),
                                  x, k1, k2, k3, k4), aux


def euler(f, x, t, dt):
    """One explicit Euler step (first order; for comparisons)."""
    k1, aux = f(x, t)
    return _axpy(dt, x, k1), aux


class Integrator(str, enum.Enum):
    """The plant's fixed-step integrator (static ``Scenario.integrator``; its string value is
    accepted wherever one is given): ``RK4`` (``"rk4"``, the default) or ``EULER``
    (``"euler"``). :meth:`step` is the method's one step."""

    RK4 = "rk4"
    EULER = "euler"

    __str__ = str.__str__
    __format__ = str.__format__

    def step(self, f, x, t, dt):
        """One step of ``f(x, t) -> (dx, aux)`` from ``x`` at ``t`` over ``dt``."""
        return (rk4 if self is Integrator.RK4 else euler)(f, x, t, dt)

    @property
    def order(self) -> int:
        """The method's order of accuracy."""
        return 4 if self is Integrator.RK4 else 1


INTEGRATORS = {m.value: m.step for m in Integrator}
