"""Figures of one run: the paper's Fig. 2–5 and the joint torques (matplotlib, no screen)."""

from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from ._io import savefig  # noqa: E402
from .dynamics import theta_from_plant  # noqa: E402

THETA_LABELS = (r"$m_1 l_{c1}^2$", r"$m_1 l_{c1}$", r"$m_2 l_{c2}^2$", r"$m_2 l_{c2}$", r"$m_2$",
                r"$I_1$", r"$I_2$")


def plot_path(rollout, scenario, ax=None):
    """Fig. 2: end-effector and object paths in the work plane, obstacle and its r-zone."""
    ax = ax or plt.subplots(figsize=(5.5, 5))[1]
    ee, tg = np.asarray(rollout.ee), np.asarray(rollout.target)
    ax.plot(tg[:, 0], tg[:, 1], "--", color="0.5", lw=1, label="object path")
    ax.plot(ee[:, 0], ee[:, 1], color="C0", lw=1.2, label="end effector")
    ax.plot(ee[0, 0], ee[0, 1], "o", color="C0", ms=4)
    c = np.asarray(scenario.obstacle.center)
    rho, r = float(scenario.obstacle.radius), float(scenario.obstacle.r)
    ax.add_patch(plt.Circle(c, rho + r, color="C3", alpha=0.12, label="r-zone"))
    ax.add_patch(plt.Circle(c, max(rho, 0.004), color="C3"))
    ax.set_aspect("equal")
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m]")
    ax.set_title("End-effector trajectory in the work plane")
    ax.legend(loc="best", fontsize=8)
    return ax


def _time_pair(ax, t, y, labels, ylabel, title):
    """Two components of ``y`` (n, 2) against time ``t`` (s) on ``ax`` (or a new one)."""
    ax = ax or plt.subplots(figsize=(6, 3.5))[1]
    for k in range(2):
        ax.plot(t, y[:, k], label=labels[k])
    ax.set_xlabel("t [s]")
    ax.set_ylabel(ylabel)
    ax.set_title(title)
    ax.legend(fontsize=8)
    ax.grid(alpha=0.3)
    return ax


def plot_image_error(rollout, ax=None):
    """Fig. 3: image error components ``xi_r - xi`` (px) against time."""
    t, e = np.asarray(rollout.t), np.asarray(rollout.xi_err)
    ax = _time_pair(ax, t, e, (r"$\tilde\xi_x$", r"$\tilde\xi_y$"), "image error [px]",
                    "Evolution of the control error (initial transient clipped)")
    lim = np.nanmax(np.abs(e[t >= min(2.0, t[-1])])) if len(t) else 1.0
    ax.set_ylim(-1.5 * lim, 1.5 * lim)
    return ax


def plot_parameters(rollout, scenario, indices, ax=None):
    """Fig. 4–5: parameter estimates against time, true values dashed."""
    ax = ax or plt.subplots(figsize=(6, 3.5))[1]
    t, th = np.asarray(rollout.t), np.asarray(rollout.theta_hat)
    true = np.asarray(theta_from_plant(scenario.plant))
    for k, i in enumerate(indices):
        ax.plot(t, th[:, i], color=f"C{k}", label=THETA_LABELS[i])
        ax.axhline(true[i], color=f"C{k}", ls="--", lw=0.8)
    ax.set_xlabel("t [s]")
    ax.set_ylabel("estimate")
    ax.set_title("Evolution of the parameters (true values dashed)")
    ax.legend(fontsize=8, ncol=2)
    ax.grid(alpha=0.3)
    return ax


def plot_torques(rollout, ax=None):
    """Joint torques (N m) against time."""
    return _time_pair(ax, np.asarray(rollout.t), np.asarray(rollout.tau),
                      (r"$\tau_1$", r"$\tau_2$"), "torque [N m]", "Joint torques")


def paper_figures(rollout, scenario, out_dir) -> list[Path]:
    """Write Fig. 2–5 and the torques as PNG files into ``out_dir``; returns their paths."""
    out_dir = Path(out_dir)
    figs = {
        "fig2_path.png": lambda ax: plot_path(rollout, scenario, ax),
        "fig3_image_error.png": lambda ax: plot_image_error(rollout, ax),
        "fig4_parameters.png": lambda ax: plot_parameters(rollout, scenario, (0, 1, 2, 3), ax),
        "fig5_parameters.png": lambda ax: plot_parameters(rollout, scenario, (4, 5, 6), ax),
        "torques.png": lambda ax: plot_torques(rollout, ax),
    }
    paths = []
    for name, draw in figs.items():
        fig, ax = plt.subplots(figsize=(5.5, 5) if name.startswith("fig2") else (6, 3.5))
        draw(ax)
        fig.tight_layout()
        paths.append(savefig(fig, out_dir / name, dpi=120))
        plt.close(fig)
    return paths
