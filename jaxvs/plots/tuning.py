"""Figures of the gain tuners (:mod:`jaxvs.tuning`; ``sweeps/tune_gains.py``,
``sweeps/tune_realistic.py``): the objective per iteration and the nominal run before and
after tuning (image error of eq. (11) in px, joint torques of eq. (15) in N m against time in
s). Each function returns a ``matplotlib.figure.Figure`` (:func:`jaxvs.plots.figure`, no
pyplot); save it with :func:`jaxvs._io.savefig`."""

from __future__ import annotations

import numpy as np

from . import figure


def loss_figure(history, grid=None):
    """The training objective per iteration (``history``: :class:`~jaxvs.tuning.TuneResult`
    ``.history``; red x: iterations with masked runs), and the best grid point's objective
    (``grid``: :func:`~jaxvs.tuning.grid_search`'s result, dashed) when given."""
    fig = figure(figsize=(6.4, 3.6), layout="constrained")
    ax = fig.subplots()
    it = np.arange(len(history["loss"]))
    ax.plot(it, history["loss"], "o-", ms=3, label="gradient (Adam), training batch")
    if grid is not None:
        ax.axhline(grid["objective"], color="C1", ls="--",
                   label=f"best of {grid['n_points']}-point grid, training batch")
    masked = np.asarray(history["n_masked"])
    if masked.any():
        ax.plot(it[masked > 0], np.asarray(history["loss"])[masked > 0], "rx",
                label="masked runs")
    ax.set_xlabel("iteration (one batch of closed-loop runs each)")
    ax.set_ylabel("objective J")
    ax.set_title("Gain tuning: objective per iteration")
    ax.grid(alpha=0.3)
    ax.legend()
    return fig


def before_after_figure(runs):
    """Image-error norm and the joint torques (two on the paper's arm, n on a planar n-link
    arm) against time of the nominal runs ``runs`` (``{label: Rollout}``, unbatched); torque
    limits robust to brief peaks (the 0.5 and 99.5 percentiles, padded)."""
    n = int(np.shape(next(iter(runs.values())).tau)[-1])
    fig = figure(figsize=(7.0, 7.0 if n <= 2 else 7.0 + 1.8 * (n - 2)), layout="constrained")
    axes = fig.subplots(1 + n, 1, sharex=True)
    taus = tuple([] for _ in range(n))
    for (label, r), color in zip(runs.items(), ("C0", "C3", "C2")):
        t = np.asarray(r.t)
        axes[0].semilogy(t, np.linalg.norm(np.asarray(r.xi_err), axis=-1) + 1e-3, color=color,
                         label=label)
        tau = np.asarray(r.tau)
        for j in range(n):
            peak = np.nanmax(np.abs(tau[:, j]))
            axes[1 + j].plot(t, tau[:, j], color=color, label=f"{label} (max |tau| {peak:.0f})")
            taus[j].append(tau[:, j])
    axes[0].set_ylabel("|image error| (px)")
    for j in range(n):
        axes[1 + j].set_ylabel(f"tau{j + 1} (N m)")
    axes[n].set_xlabel("t (s)")
    axes[0].set_title("Nominal scenario before and after tuning")
    for j in range(n):  # robust limits: brief peaks at the r-zone entry/exit are clipped
        a = np.concatenate(taus[j])
        lo, hi = np.nanpercentile(a, [0.5, 99.5])
        pad = 0.5 * (hi - lo)
        axes[1 + j].set_ylim(lo - pad, hi + pad)
        axes[1 + j].legend(fontsize=7, loc="upper right")
    for ax in axes:
        ax.grid(alpha=0.3)
    axes[0].legend(fontsize=8)
    return fig


def stages_loss_figure(stages, title="Tuning for the realistic scenario (red x: masked runs)"):
    """The training objective per iteration of a staged tuning (``stages``: ``[{"horizon_s",
    "loss", "n_masked"}]``, :func:`jaxvs.tuning.staged.tune_staged`), one line per stage."""
    fig = figure(figsize=(6.4, 3.6), layout="constrained")
    ax = fig.subplots()
    start = 0
    for k, st in enumerate(stages):
        loss = np.asarray(st["loss"])
        it = start + np.arange(loss.size)
        ax.semilogy(it, loss, "o-", ms=3, label=f"stage {k + 1}: horizon {st['horizon_s']:g} s")
        masked = np.asarray(st["n_masked"])
        if masked.any():
            ax.semilogy(it[masked > 0], loss[masked > 0], "rx")
        start += loss.size
    ax.set_xlabel("iteration (one gradient step on the training batch)")
    ax.set_ylabel("training objective J")
    ax.set_title(title, fontsize=9)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    return fig


def nominal_runs_figure(runs, tau_max, title):
    """Image-error norm (the 320 px image edge dashed) and both joint torques (the limits
    ``tau_max`` (2,) N m dashed) against time of nominal runs ``runs``: ``{label: {"t",
    "xi_err", "tau", "status", "t_fail"}}`` (``t_fail`` s or ``None``, marked dotted)."""
    fig = figure(figsize=(8.0, 7.5), layout="constrained")
    axes = fig.subplots(3, 1, sharex=True)
    for (label, r), color in zip(runs.items(), ("C3", "C0", "C2")):
        t = np.asarray(r["t"])
        e = np.linalg.norm(np.asarray(r["xi_err"]), axis=-1)
        axes[0].semilogy(t, e + 1e-2, color=color, label=f"{label}: {r['status']}")
        if r["t_fail"] is not None:
            for ax in axes:
                ax.axvline(r["t_fail"], color=color, ls=":", lw=1.2)
            axes[0].annotate(f"{r['status']} at {r['t_fail']:.2f} s", (r["t_fail"], 300),
                             color=color, fontsize=8, ha="left", va="top", xytext=(4, 0),
                             textcoords="offset points")
        tau = np.asarray(r["tau"])
        for j in range(2):
            peak = np.nanmax(np.abs(tau[:, j])) if np.isfinite(tau[:, j]).any() else np.nan
            axes[1 + j].plot(t, tau[:, j], color=color, lw=0.8,
                             label=f"{label} (max |tau| {peak:.0f} N m)")
    for j in range(2):
        for s in (1, -1):
            axes[1 + j].axhline(s * tau_max[j], color="k", ls="--", lw=0.8)
        axes[1 + j].set_ylabel(f"tau{j + 1} (N m)")
        axes[1 + j].legend(fontsize=7, loc="upper right")
    axes[0].axhline(320, color="0.5", ls="--", lw=0.8)
    axes[0].text(0.0, 330, "image edge (320 px)", fontsize=7, color="0.4", va="bottom")
    axes[0].set_ylabel("|image error| (px)")
    axes[0].legend(fontsize=8, loc="lower right")
    axes[2].set_xlabel("t (s)")
    for ax in axes:
        ax.grid(alpha=0.3)
    axes[0].set_title(title, fontsize=9)
    return fig
