"""Figures of the Section 5 checks (:mod:`jaxvs.analysis.theory`, ``sweeps/theory_check.py``). Each
function returns a ``matplotlib.figure.Figure`` made without pyplot (no backend choice, no
global figure list); save it with :func:`jaxvs._io.savefig`. Inputs are NumPy arrays; NaN
and infinite entries (failed runs, samples without a bound) are left out."""

from __future__ import annotations

import numpy as np

from . import figure


def _ok(*arrays):
    m = np.ones(np.shape(arrays[0]), bool)
    for a in arrays:
        a = np.asarray(a, np.float64)
        m &= np.isfinite(a) & (a > 0)
    return m


def _positive(arrays):
    v = np.concatenate([np.ravel(a) for a in arrays]) if arrays else np.zeros(0)
    return v[np.isfinite(v) & (v > 0)]


def _diagonal(ax, xs, ys):
    x, y = _positive(xs), _positive(ys)
    if x.size == 0 or y.size == 0:
        return
    lo, hi = min(x.min(), y.min()) / 2, max(x.max(), y.max()) * 2
    ax.plot([lo, hi], [lo, hi], color="k", lw=1, label="measured = predicted")
    for k in (1, 2, 3):
        ax.plot([lo, hi], [lo / 10 ** k, hi / 10 ** k], color="0.6", lw=0.7, ls=":")
    ax.set_xlim(lo, hi)
    ax.set_ylim(y.min() / 3, hi)


def measured_vs_predicted(points):
    """Log–log measured against predicted, one marker per run, the diagonal drawn (dotted:
    one, two, three orders below). ``points``: ``{label: {name: (n,) array}}`` with the
    :class:`jaxvs.analysis.theory.Summary` fields ``V_late``, ``ultimate``, ``ultimate_restart``,
    ``envelope_late``, ``envelope_late_restart``, ``e_late``, ``e_bound``,
    ``e_bound_restart``. Left: late-time max V against the envelope of eq. (30) in the late
    window (filled: from t = 0, docs/model.md §13; open: restarted after the transient) and the
    ultimate
    bound rho/gamma (×: from t = 0, +: restarted). Right: late
    max ``|e|`` against its bound (filled: envelope from t = 0; open: restarted)."""
    fig = figure(figsize=(12, 5.2), layout="constrained")
    axV, axE = fig.subplots(1, 2)
    xs_v, ys_v, xs_e, ys_e = [], [], [], []
    for i, (label, d) in enumerate(points.items()):
        col = f"C{i % 10}"
        y = np.asarray(d["V_late"], np.float64)
        for key, style in (("envelope_late", dict(marker="o")),
                           ("envelope_late_restart", dict(marker="o", facecolors="none")),
                           ("ultimate", dict(marker="x")),
                           ("ultimate_restart", dict(marker="+"))):
            x = np.asarray(d[key], np.float64)
            m = _ok(x, y)
            kw = dict(style)
            if kw.get("facecolors") == "none":
                kw["edgecolors"] = col
            else:
                kw["color"] = col
            axV.scatter(x[m], y[m], s=14, lw=0.8, alpha=0.7,
                        label=label if key == "envelope_late" else None, **kw)
            xs_v.append(x[m]), ys_v.append(y[m])
        y = np.asarray(d["e_late"], np.float64)
        for key, face in (("e_bound", col), ("e_bound_restart", "none")):
            x = np.asarray(d[key], np.float64)
            m = _ok(x, y)
            axE.scatter(x[m], y[m], s=14, lw=0.8, alpha=0.7, facecolors=face, edgecolors=col,
                        label=label if key == "e_bound" else None)
            xs_e.append(x[m]), ys_e.append(y[m])
    _diagonal(axV, xs_v, ys_v)
    _diagonal(axE, xs_e, ys_e)
    for ax in (axV, axE):
        ax.set_xscale("log")
        ax.set_yscale("log")
        ax.grid(True, which="both", alpha=0.3)
    axV.set_xlabel("predicted: late envelope (● from t = 0, ○ restarted); "
                   "ρ/γ (× from t = 0, + restarted)")
    axV.set_ylabel("measured: max V over the late window")
    axV.set_title("Lyapunov function V (eq. 22) against eq. (30)")
    axE.set_xlabel("predicted |e| bound (● envelope from t = 0, ○ restarted)")
    axE.set_ylabel("measured: max |e| over the late window (px)")
    axE.set_title("image error against the bound from V (Prop. 5.1 c)")
    axV.legend(fontsize=7, loc="upper left")
    return fig


def envelopes(t, V, env, env_restart, eps=None, eps_paper=None, labels=None):
    """V(t) of a few runs with the envelope of eq. (30) from t = 0 (dashed) and restarted
    after the transient (dotted), log scale; with ``eps`` and ``eps_paper`` ((k, T, 2)) a
    second panel of ``|eps|`` (solid) and the paper's ``|eps_paper|`` (thin dashed). ``t`` (T,),
    the others (k, T)."""
    t = np.asarray(t, np.float64)
    V, env, env_r = (np.asarray(a, np.float64) for a in (V, env, env_restart))
    k = V.shape[0]
    labels = labels or [f"run {i}" for i in range(k)]
    two = eps is not None
    fig = figure(figsize=(11, 7.5 if two else 4.5), layout="constrained")
    axes = np.atleast_1d(fig.subplots(2 if two else 1, 1, sharex=True))
    ax = axes[0]
    for i in range(k):
        col = f"C{i % 10}"
        ax.plot(t, V[i], color=col, lw=1.2, label=f"V, {labels[i]}")
        ax.plot(t, np.where(np.isfinite(env[i]), env[i], np.nan), color=col, ls="--", lw=1)
        ax.plot(t, np.where(np.isfinite(env_r[i]), env_r[i], np.nan), color=col, ls=":",
                lw=1.2)
    ax.plot([], [], color="k", ls="--", lw=1, label="envelope from t = 0 (docs/model.md §13)")
    ax.plot([], [], color="k", ls=":", lw=1.2, label="envelope restarted after transient")
    ax.set_yscale("log")
    ax.set_ylabel("V (eq. 22)")
    ax.grid(True, which="both", alpha=0.3)
    ax.legend(fontsize=8, ncol=2)
    ax.set_title("V(t) ≤ V(t0) e^{-γ(t-t0)} + ρ(t)/γ (1 - e^{-γ(t-t0)})  (eq. 30)")
    if two:
        ax = axes[1]
        e, ep = np.asarray(eps, np.float64), np.asarray(eps_paper, np.float64)
        for i in range(k):
            col = f"C{i % 10}"
            ax.plot(t, np.linalg.norm(e[i], axis=-1), color=col, lw=1.1)
            ax.plot(t, np.linalg.norm(ep[i], axis=-1), color=col, lw=0.8, ls="--")
            ax.plot(t, np.linalg.norm(e[i] - ep[i], axis=-1), color=col, lw=0.7, alpha=0.5)
        ax.plot([], [], color="k", lw=1.1, label="|ε| exact, H (qr'' − d/dt qr')")
        ax.plot([], [], color="k", lw=0.8, ls="--", label="|ε_paper| = |H J⁻¹ Λ J_o ε_o|")
        ax.plot([], [], color="k", lw=0.7, alpha=0.5, label="|ε − ε_paper|")
        ax.set_yscale("log")
        ax.set_ylabel("N m")
        ax.grid(True, which="both", alpha=0.3)
        ax.legend(fontsize=8)
    axes[-1].set_xlabel("t (s)")
    return fig
