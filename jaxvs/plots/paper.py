"""Figures of one run: the paper's Fig. 2–5 and the joint torques.

They serve the paper's arm and a planar n-link arm (:class:`~jaxvs.PlanarArm`, docs/model.md
§14) alike: on an arm the path figure also draws the links at the start, at the closest
approach to the obstacle and at the end (:func:`draw_arm`), the parameter figures label the
3n entries ``m_i lc_i² + I_i, m_i lc_i, m_i`` per link, and the torque figure has n curves.

The functions draw on ``matplotlib.figure.Figure`` objects, so they need no pyplot state and
no backend choice (importing this module changes nothing in matplotlib). They cope with
diverged runs, whose trajectory samples after the failure are NaN (docs/model.md §8.5): what
is finite is drawn and the failure time is marked.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from .._io import savefig
from ..model.dynamics import Plant
from ..model.impedance import Obstacle, Wall
from . import figure

THETA_LABELS = (r"$m_1 l_{c1}^2$", r"$m_1 l_{c1}$", r"$m_2 l_{c2}^2$", r"$m_2 l_{c2}$", r"$m_2$",
                r"$I_1$", r"$I_2$")


def theta_labels(size: int):
    """Labels of the ``size`` entries of ``theta``: the paper's 7 (:data:`THETA_LABELS`), or
    the 3n of a planar arm (docs/model.md §14), ``m_i lc_i² + I_i, m_i lc_i, m_i`` per link."""
    if size == len(THETA_LABELS):
        return THETA_LABELS
    out = []
    for i in range(1, size // 3 + 1):
        out += [rf"$m_{i} l_{{c{i}}}^2 + I_{i}$", rf"$m_{i} l_{{c{i}}}$", rf"$m_{i}$"]
    return tuple(out)


def joint_positions(plant, q):
    """The base, the joints and the tip, ``(n + 1, 2)`` m, of the arm ``plant`` (any
    :class:`~jaxvs.model.robot.Arm`: its :meth:`~jaxvs.model.robot.Arm.link_lengths`) at the
    joint angles ``q`` (n,) rad (docs/model.md §1: ``q1`` from the downward vertical,
    absolute angles the running sums)."""
    lengths = np.asarray(plant.link_lengths(), np.float64)
    phi = np.cumsum(np.asarray(q, np.float64))
    steps = lengths[:, None] * np.stack([np.sin(phi), -np.cos(phi)], -1)
    return np.concatenate([np.zeros((1, 2)), np.cumsum(steps, 0)])


def draw_arm(ax, plant, q, *, color="0.3", label=None, alpha=1.0):
    """The links of ``plant`` at the joint angles ``q`` on ``ax``: a line from the base
    through the joints to the tip (the camera), joints as dots, the base as a square."""
    pts = joint_positions(plant, q)
    ax.plot(pts[:, 0], pts[:, 1], "-o", color=color, lw=2.0, ms=4, alpha=alpha, zorder=5,
            label=label)
    ax.plot(0.0, 0.0, "s", color="k", ms=7, zorder=6)
    return pts
FIGSIZE = {"path": (5.5, 5), "time": (6, 3.5)}


def new_axes(figsize):
    """A fresh ``Figure`` with one ``Axes`` (no pyplot, no backend); returns the axes."""
    return figure(figsize=figsize).subplots()


def _finite_rows(a):
    """Boolean mask of the rows of ``a`` (n, ...) whose entries are all finite."""
    a = np.asarray(a, np.float64)
    return np.isfinite(a.reshape(a.shape[0], -1)).all(axis=1) if a.size else np.zeros(0, bool)


def _t_fail(rollout):
    """The failure time of ``rollout`` (s), or None when it did not fail."""
    try:
        t = float(np.asarray(rollout.metrics.t_fail))
    except (AttributeError, TypeError):
        return None
    return t if np.isfinite(t) else None


def _series(ax, t, y, **kwargs):
    """``ax.plot(t, y)`` plus a dot at every finite sample with no finite neighbour (a line
    through one sample is invisible, as before a failure with a coarse ``save_every``)."""
    (line,) = ax.plot(t, y, **kwargs)
    ok = np.isfinite(np.asarray(y, np.float64))
    if ok.any():
        pad = np.concatenate([[False], ok, [False]])
        alone = ok & ~pad[:-2] & ~pad[2:]
        if alone.any():
            ax.plot(np.asarray(t)[alone], np.asarray(y)[alone], "o", ms=3,
                    color=line.get_color())
    return line


def _time_axis(ax, t):
    """The time axis spans the whole run, also the NaN tail of a diverged one."""
    t = np.asarray(t, np.float64)
    if len(t) > 1 and np.isfinite(t[[0, -1]]).all():
        ax.set_xlim(t[0], t[-1])


def _mark_failure(ax, rollout):
    """A vertical red line at the failure time, when the run diverged."""
    t = _t_fail(rollout)
    if t is not None:
        ax.axvline(t, color="C3", ls="-.", lw=1, label=f"diverged at t = {t:.3g} s")


def _draw_wall(ax, obstacle, points):
    """A :class:`~jaxvs.Wall` as a line and its r-zone as a strip, over the stretch of the
    wall that the finite ``points`` (n, 2) project onto, plus 10 cm each side."""
    from matplotlib.patches import Polygon

    c = np.asarray(obstacle.center, np.float64)
    n = np.asarray(obstacle.normal, np.float64)
    n = n / np.hypot(*n)
    u = np.array([-n[1], n[0]])  # along the wall
    pts = points[_finite_rows(points)] if len(points) else np.zeros((0, 2))
    s = (pts - c) @ u if len(pts) else np.zeros(1)
    a, b = s.min() - 0.1, s.max() + 0.1
    r = float(obstacle.r)
    ax.add_patch(Polygon([c + a * u, c + b * u, c + b * u + r * n, c + a * u + r * n],
                         color="C3", alpha=0.12, zorder=1, label=f"r-zone (r = {r:g} m)"))
    ax.plot(*np.stack([c + a * u, c + b * u]).T, color="C3", lw=3, zorder=1, label="wall")
    w = 0.03  # m: the solid side, hatched
    ax.add_patch(Polygon([c + a * u, c + b * u, c + b * u - w * n, c + a * u - w * n],
                         fill=False, hatch="///", color="C3", lw=0, zorder=1))


def _at_least_square(ax, ratio=0.6):
    """Widen the shorter axis range to ``ratio`` times the longer one (equal aspect keeps a
    long straight wall from flattening the plot into a strip)."""
    (x0, x1), (y0, y1) = ax.get_xlim(), ax.get_ylim()
    span = ratio * max(x1 - x0, y1 - y0)
    if x1 - x0 < span:
        m = 0.5 * (x0 + x1)
        ax.set_xlim(m - span / 2, m + span / 2)
    if y1 - y0 < span:
        m = 0.5 * (y0 + y1)
        ax.set_ylim(m - span / 2, m + span / 2)


def _arm_poses(rollout):
    """``[(sample index, label)]`` of the poses the path figure draws: the start, the
    closest approach to the obstacle (the arm bent round it) and the last finite sample."""
    q = np.asarray(rollout.q, np.float64)
    ok = _finite_rows(q)
    if not ok.any():
        return []
    t = np.asarray(rollout.t, np.float64)
    first, last = int(np.argmax(ok)), len(ok) - 1 - int(np.argmax(ok[::-1]))
    out = [(first, f"arm at t = {t[first]:.3g} s")]
    clr = np.asarray(getattr(rollout, "clearance", np.full(len(q), np.nan)), np.float64)
    clr = np.where(ok & np.isfinite(clr), clr, np.inf)
    if np.isfinite(clr).any():
        k = int(np.argmin(clr))
        if k not in (first, last):
            out.append((k, f"arm at t = {t[k]:.3g} s (closest to the obstacle)"))
    if last != first:
        out.append((last, f"arm at t = {t[last]:.3g} s"))
    return out


def _draw_circle(ax, obstacle, points):
    """A circular :class:`~jaxvs.Obstacle` (a dot when its radius is 0) and its r-zone."""
    from matplotlib.patches import Circle

    c = np.asarray(obstacle.center, np.float64)
    rho, r = float(obstacle.radius), float(obstacle.r)
    ax.add_patch(Circle(c, rho + r, color="C3", alpha=0.12, zorder=1,
                        label=f"r-zone (r = {r:g} m)"))
    ax.add_patch(Circle(c, max(rho, 0.004), color="C3", zorder=1,
                        label="obstacle" + (f" (radius {rho:g} m)" if rho > 0 else " (a point)")))


# How each obstacle kind is drawn (an obstacle of another class is left out of the figure).
OBSTACLE_DRAWINGS = {Obstacle: _draw_circle, Wall: _draw_wall}


def plot_path(rollout, scenario, ax=None, *, links=None):
    """Fig. 2: end-effector and object paths in the work plane, the obstacle
    (:data:`OBSTACLE_DRAWINGS`: a circle, or a wall drawn as a line), its r-zone and the start
    point. The object path is drawn dashed on top of the end-effector line so that it stays
    visible where the two coincide. ``links`` (default: on any arm but the paper's
    :class:`~jaxvs.Plant`, whose figure is the paper's; docs/model.md §14): also draw the
    arm's links at the start, at the closest approach to the obstacle and at the end
    (:func:`draw_arm`)."""
    ax = ax or new_axes(FIGSIZE["path"])
    ee, tg = np.asarray(rollout.ee, np.float64), np.asarray(rollout.target, np.float64)
    ax.plot(ee[:, 0], ee[:, 1], color="C0", lw=2.2, alpha=0.55, label="end effector", zorder=2)
    ax.plot(tg[:, 0], tg[:, 1], ls=(0, (4, 3)), color="k", lw=1.0, label="object path",
            zorder=3)
    ok = _finite_rows(ee)
    if ok.any():
        i0 = int(np.argmax(ok))
        ax.plot(ee[i0, 0], ee[i0, 1], "o", color="C0", mec="k", ms=6, zorder=4,
                label="start (end effector)")
        i1 = len(ok) - 1 - int(np.argmax(ok[::-1]))
        if _t_fail(rollout) is not None and i1 > i0:
            ax.plot(ee[i1, 0], ee[i1, 1], "X", color="C3", mec="k", ms=7, zorder=4,
                    label="last sample before divergence")
    draw = OBSTACLE_DRAWINGS.get(type(scenario.obstacle))
    if draw is not None:
        draw(ax, scenario.obstacle, np.concatenate([ee, tg]))
    wall = draw is _draw_wall  # a long straight line: keep the plot from flattening
    if links is None:
        links = not isinstance(scenario.plant, Plant)
    if links:
        for k, (i, label) in enumerate(_arm_poses(rollout)):
            draw_arm(ax, scenario.plant, np.asarray(rollout.q)[i], label=label,
                     color=("0.55", "C2", "0.15")[min(k, 2)])
    ax.set_aspect("equal")
    ax.autoscale_view()
    if wall:
        _at_least_square(ax)
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m]")
    ax.set_title("End-effector trajectory in the work plane")
    if wall:  # the free side above the data is empty; two columns keep the legend short
        ax.legend(loc="upper center", fontsize=8, ncol=2)
    else:
        ax.legend(loc="best", fontsize=8)
    return ax


def _time_pair(ax, t, y, labels, ylabel, title):
    """The components of ``y`` (n, k) (two on the paper's arm) against time ``t`` (s) on
    ``ax`` (or a new one), one label each."""
    ax = ax or new_axes(FIGSIZE["time"])
    for k in range(len(labels)):
        _series(ax, t, y[:, k], label=labels[k])
    _time_axis(ax, t)
    ax.set_xlabel("t [s]")
    ax.set_ylabel(ylabel)
    ax.set_title(title)
    ax.grid(alpha=0.3)
    return ax


def _finite_absmax(a):
    """Largest finite ``|a|``, or None when no entry is finite."""
    a = np.abs(np.asarray(a, np.float64))
    a = a[np.isfinite(a)]
    return float(a.max()) if a.size else None


def plot_image_error(rollout, ax=None, *, transient=2.0):
    """Fig. 3: image error components ``xi_r - xi`` (px) against time. The vertical range is
    set by the error after ``transient`` (s), so the initial transient is clipped."""
    t, e = np.asarray(rollout.t, np.float64), np.asarray(rollout.xi_err, np.float64)
    clip = len(t) > 0 and t[-1] > transient
    title = ("Evolution of the control error"
             + (f" (range set by t >= {transient:g} s)" if clip else ""))
    ax = _time_pair(ax, t, e, (r"$\tilde\xi_x$", r"$\tilde\xi_y$"), "image error [px]", title)
    lim = (_finite_absmax(e[t >= transient]) if clip else None) or _finite_absmax(e)
    if lim:
        ax.set_ylim(-1.5 * lim, 1.5 * lim)
    _mark_failure(ax, rollout)
    ax.legend(fontsize=8)
    return ax


def plot_parameters(rollout, scenario, indices, ax=None):
    """Fig. 4–5: the law's parameter estimates (``rollout.theta_hat``) against time, the true
    values (``scenario.plant.theta()``) dashed."""
    ax = ax or new_axes(FIGSIZE["time"])
    t, th = np.asarray(rollout.t), np.asarray(rollout.theta_hat)
    true = np.asarray(scenario.plant.theta(), np.float64)
    labels = theta_labels(th.shape[-1])
    for k, i in enumerate(indices):
        _series(ax, t, th[:, i], color=f"C{k}", label=labels[i])
        ax.axhline(true[i], color=f"C{k}", ls="--", lw=0.8)
    _time_axis(ax, t)
    _mark_failure(ax, rollout)
    ax.set_xlabel("t [s]")
    ax.set_ylabel("estimate")
    ax.set_title("Evolution of the parameters (true values dashed)")
    ax.legend(fontsize=8, ncol=2)
    ax.grid(alpha=0.3)
    return ax


def plot_torques(rollout, ax=None):
    """Joint torques (N m, one curve per joint) against time, at the saved samples. The true
    peak over every step (``metrics.max_tau``) is marked by dotted lines at ``±max |tau|``:
    with ``save_every > 1`` the saved samples can miss it."""
    t, tau = np.asarray(rollout.t, np.float64), np.asarray(rollout.tau, np.float64)
    title = "Joint torques"
    if len(t) > 1:
        title += f" (samples every {1000 * (t[1] - t[0]):.3g} ms)"
    labels = tuple(rf"$\tau_{j + 1}$" for j in range(tau.shape[-1]))
    ax = _time_pair(ax, t, tau, labels, "torque [N m]", title)
    peak = None
    try:
        peak = float(np.asarray(rollout.metrics.max_tau))
    except (AttributeError, TypeError):
        pass
    if peak is not None and np.isfinite(peak) and peak > 0:
        ax.axhline(peak, color="0.3", ls=":", lw=1,
                   label=f"±max |τ| over all steps = {peak:.1f} N m")
        ax.axhline(-peak, color="0.3", ls=":", lw=1)
        ax.set_ylim(-1.1 * peak, 1.1 * peak)  # every saved |tau| is <= peak
    _mark_failure(ax, rollout)
    ax.legend(fontsize=8)
    return ax


def paper_figures(rollout, scenario, out_dir) -> list[Path]:
    """Write Fig. 2–5 and the torques as PNG files into ``out_dir``; returns their paths.
    On a planar n-link arm (docs/model.md §14) Fig. 2 draws the links (:func:`plot_path`),
    Fig. 4 holds the parameters of links 1 to n - 1 and Fig. 5 those of link n. A law
    without a parameter estimate (``rollout.theta_hat`` of shape (T, 0)) has no Fig. 4–5."""
    out_dir = Path(out_dir)
    transient = float(np.asarray(getattr(scenario, "transient", 2.0)))
    p = int(np.shape(rollout.theta_hat)[-1])
    first, second = ((0, 1, 2, 3), (4, 5, 6)) if p == 7 else (tuple(range(p - 3)),
                                                              tuple(range(p - 3, p)))
    figs = {
        "fig2_path.png": lambda ax: plot_path(rollout, scenario, ax),
        "fig3_image_error.png": lambda ax: plot_image_error(rollout, ax, transient=transient),
        "fig4_parameters.png": lambda ax: plot_parameters(rollout, scenario, first, ax),
        "fig5_parameters.png": lambda ax: plot_parameters(rollout, scenario, second, ax),
        "torques.png": lambda ax: plot_torques(rollout, ax),
    }
    if p == 0:
        del figs["fig4_parameters.png"], figs["fig5_parameters.png"]
    paths = []
    for name, draw in figs.items():
        ax = new_axes(FIGSIZE["path"] if name.startswith("fig2") else FIGSIZE["time"])
        draw(ax)
        ax.figure.tight_layout()
        paths.append(savefig(ax.figure, out_dir / name, dpi=120))
    return paths
