"""Where a run's task lies in the arm's workspace (NumPy, batched scenarios or single ones).

:func:`start_clearance` is the obstacle distance ``|d|`` of eq. (1) at ``t = 0``
(:meth:`~jaxvs.model.impedance.Shape.distance_np`: signed for a wall, docs/model.md §5), from
the forward kinematics ``p(q) = sum_i l_i [sin phi_i, -cos phi_i]`` (docs/model.md §1, §14;
``phi_i = q1 + ... + q_i``; for the paper's arm ``(l1 sin q1 + l2 sin(q1+q2), -l1 cos q1 -
l2 cos(q1+q2))``) of the true plant: a run starts inside the r-zone when it is below
``obstacle.r``.

:func:`reach_margin` is how far inside the arm's reach ``l1 + ... + ln`` the end effector must
stay to do the task: the object path over the run's duration (the phase span it traverses, at
most one full turn; :meth:`~jaxvs.model.target.Path.position_np`), with every point moved to
the static equilibrium of the impedance filter (eq. 10–11) under the fictitious force of
eq. (1) (:meth:`~jaxvs.model.impedance.ForceMode.equilibrium_np`, the obstacle's
``equilibrium_np``). With the object at distance ``a`` from the obstacle surface (``a < r``
for the refractory force, any ``a`` for the attractive one), the filter holds the end effector
on the same ray from a circle's centre (along the normal of a wall) at ``a' = a + (r - a) k /
(k + K_k)`` (``k`` the force stiffness, ``K_k`` the mean of the impedance stiffness
diagonal): ``K_k (a' - a) = k (r - a')``. A negative margin means the task asks the end
effector to leave the workspace.
"""

from __future__ import annotations

import jax
import numpy as np

from .impedance import ForceMode

PATH_SAMPLES = 721  # points on the traversed arc (at most one full circle: 0.5 degree apart)


def _f64(x):
    return np.asarray(x, np.float64)


def end_effector(plant, q):
    """``p(q)`` (..., 2) in m, float64 NumPy, of any arm (its
    :meth:`~jaxvs.model.robot.Arm.link_lengths`): ``sum_i l_i [sin phi_i, -cos phi_i]``."""
    phi, l = np.cumsum(_f64(q), -1), _f64(plant.link_lengths())
    return np.stack([np.sum(l * np.sin(phi), -1), -np.sum(l * np.cos(phi), -1)], -1)


def start_clearance(sc):
    """The obstacle distance ``|d|`` (m) of ``p(q0)``, shape of the run axes
    (:meth:`~jaxvs.model.impedance.Shape.distance_np`: ``|p - center| - radius`` for a
    circle, the signed distance ``n_hat . (p - center)`` for a wall)."""
    return sc.obstacle.distance_np(end_effector(sc.plant, sc.q0))


def started_in_zone(sc):
    """True where the run starts inside the obstacle's r-zone (``start_clearance < r``)."""
    return start_clearance(sc) < _f64(sc.obstacle.r)


def reach_margin(sc, block=4096):
    """``l1 + ... + ln - max_t |p_eq(t)|`` (m) per run (see the module docstring); ``block``
    runs are evaluated at a time to bound memory."""
    batched = np.ndim(sc.q0) == 2
    n = np.shape(sc.q0)[0] if batched else 1
    out = np.empty(n)
    for start in range(0, n, block):
        sl = slice(start, min(start + block, n))
        pick = (lambda a: _f64(a)[sl]) if batched else (lambda a: _f64(a)[None])
        out[sl] = _reach_margin(sc, pick)
    return out if batched else out[0]


def _reach_margin(sc, pick):
    path, obstacle = (jax.tree_util.tree_map(pick, k) for k in (sc.path, sc.obstacle))
    omega = np.asarray(path.omega)
    kk = pick(sc.gains.Kk).mean(-1)
    # the angles omega t + phase traversed (at most one full turn): the path at omega = 1 and
    # t = the angle swept
    span = np.sign(omega) * np.minimum(np.abs(omega) * sc.duration, 2 * np.pi)
    t = span[None] * np.linspace(0.0, 1.0, PATH_SAMPLES)[:, None]        # (k, runs)
    path = path.replace(omega=np.ones_like(omega))
    s = np.swapaxes(path.position_np(t), 0, 1)                          # (runs, k, 2)
    s = ForceMode(sc.force_mode).equilibrium_np(obstacle, s, kk)
    reach = pick(sc.plant.link_lengths()).sum(-1)
    return reach - np.linalg.norm(s, axis=-1).max(-1)
