"""Figures of the camera study (:mod:`jaxvs.studies.camera`, ``sweeps/camera_study.py``):
error and failure rate against the camera's frame rate (Hz, at zero latency) and latency
(ms, at one frame rate), docs/model.md §11. Inputs are :func:`jaxvs.studies.camera.point_rows`
rows; missing values (every run failed) are left out. Each function returns a
``matplotlib.figure.Figure`` (:func:`jaxvs.plots.figure`); save it with
:func:`jaxvs._io.savefig`."""

from __future__ import annotations

import numpy as np

from . import figure

_NAN = float("nan")


def _column(rows, idx, key):
    return np.array([_NAN if rows[i][key] is None else rows[i][key] for i in idx])


def _log_if_positive(ax, *values):
    """Log y axis when the plotted values include a positive finite one."""
    v = np.concatenate([np.ravel(a) for a in values])
    if np.any(np.isfinite(v) & (v > 0)):
        ax.set_yscale("log")


def sweeps_of(rows, latency_rate):
    """Row indices of the frame-rate sweep (latency 0, by frame rate) and of the latency
    sweep (at ``latency_rate`` Hz, by latency)."""
    fr = sorted((r["frame_rate_hz"], i) for i, r in enumerate(rows) if r["latency_ms"] == 0)
    lat = sorted((r["latency_ms"], i) for i, r in enumerate(rows)
                 if abs(r["frame_rate_hz"] - latency_rate) < 1e-9)
    return [i for _, i in fr], [i for _, i in lat]


def camera_figure(rows, latency_rate, title):
    """Median/p95 ISE, median/max max error and failure rate against the frame rate (at
    zero latency) and the latency (at ``latency_rate`` Hz)."""
    fr, lat = sweeps_of(rows, latency_rate)
    fig = figure(figsize=(10, 8.5), layout="constrained")
    axes = fig.subplots(3, 2, squeeze=False, sharex="col")
    cols = [(fr, "frame_rate_hz", "camera frame rate (Hz), latency 0 ms", True),
            (lat, "latency_ms", f"camera latency (ms), {latency_rate:g} Hz", False)]
    for c, (idx, key, label, logx) in enumerate(cols):
        x = np.array([rows[i][key] for i in idx])
        get = lambda k: _column(rows, idx, k)  # noqa: E731
        nom_failed = np.array([rows[i]["nominal"]["status"] != "ok" for i in idx], bool)
        # A failed run's metrics stop at its failure: the nominal is drawn where it ran through.
        nom = lambda k: np.array([_NAN if rows[i]["nominal"][k] is None or f  # noqa: E731
                                  else rows[i]["nominal"][k] for i, f in zip(idx, nom_failed)])
        for ax, metric, (mid, top), ylabel in (
                (axes[0, c], "ise", (("median_ise", "median (runs that did not fail)"),
                                     ("p95_ise", "95th percentile")), "ISE (px² s)"),
                (axes[1, c], "max_err", (("median_max_err", "median"),
                                         ("max_max_err", "worst")), "max |e| after 2 s (px)")):
            ax.plot(x, get(mid[0]), "o-", label=mid[1])
            ax.plot(x, get(top[0]), "s--", label=top[1])
            ax.plot(x, nom(metric), "kx", label="nominal plant (where it did not fail)")
            _log_if_positive(ax, get(mid[0]), get(top[0]), nom(metric))
            ax.set_ylabel(ylabel)
        ax = axes[2, c]
        ax.plot(x, 100 * get("failure_rate"), "o-", color="C3", label="Monte Carlo runs")
        if nom_failed.any():
            ax.plot(x[nom_failed], np.full(nom_failed.sum(), 100.0), "kx",
                    label="nominal plant failed")
        ax.set_ylim(-4, 104)
        ax.set_ylabel("failed runs (%)")
        ax.set_xlabel(label)
        for ax, what in zip(axes[:2, c], ("ise", "max_err")):
            if not np.isfinite(get(f"median_{what}")).any():
                ax.text(0.5, 0.5, "no run without failure" if what == "ise" else
                        "no run without failure past 2 s", transform=ax.transAxes,
                        ha="center", va="center", color="C3")
        for ax in axes[:, c]:
            if logx and x.size and np.all(x > 0):
                ax.set_xscale("log")
            ax.grid(alpha=0.3)
            if x.size:
                ax.legend(fontsize=7)
    fig.suptitle(title, fontsize=10)
    return fig


def camera_heatmap(rows, title):
    """Failure rate and median ISE over a product grid of frame rate x latency."""
    fs = sorted({r["frame_rate_hz"] for r in rows})
    ls = sorted({r["latency_ms"] for r in rows})
    F = np.full((len(ls), len(fs)), np.nan)
    ISE = np.full_like(F, np.nan)
    for r in rows:
        i, j = ls.index(r["latency_ms"]), fs.index(r["frame_rate_hz"])
        F[i, j] = 100 * r["failure_rate"]
        ISE[i, j] = np.nan if r["median_ise"] is None else np.log10(r["median_ise"])
    fig = figure(figsize=(11, 4.5), layout="constrained")
    for ax, Z, lab, cmap in zip(fig.subplots(1, 2), (F, ISE),
                                ("failed runs (%)", "log10 median ISE (px² s)"),
                                ("Reds", "viridis")):
        ax.set_facecolor("0.85")
        im = ax.imshow(Z, origin="lower", aspect="auto", cmap=cmap)
        fig.colorbar(im, ax=ax, label=lab)
        for i in range(len(ls)):
            for j in range(len(fs)):
                if np.isfinite(Z[i, j]):
                    ax.text(j, i, f"{Z[i, j]:.0f}" if cmap == "Reds" else f"{Z[i, j]:.1f}",
                            ha="center", va="center", fontsize=7)
        ax.set_xticks(range(len(fs)), [f"{v:g}" for v in fs])
        ax.set_yticks(range(len(ls)), [f"{v:g}" for v in ls])
        ax.set_xlabel("frame rate (Hz)")
        ax.set_ylabel("latency (ms)")
    fig.suptitle(title, fontsize=10)
    return fig


def forms_figure(rows_by_form, latency_rate, title):
    """The update forms of the digital controller (docs/model.md §11) side by side: median
    ISE and failure rate against the frame rate (zero latency) and the latency
    (``latency_rate`` Hz), one line per form (``rows_by_form``: ``{form: rows}``, the same
    grid and plants)."""
    fig = figure(figsize=(10, 6), layout="constrained")
    axes = fig.subplots(2, 2, squeeze=False, sharex="col")
    for k, (form, rows) in enumerate(rows_by_form.items()):
        fr, lat = sweeps_of(rows, latency_rate)
        for c, (idx, key) in enumerate(((fr, "frame_rate_hz"), (lat, "latency_ms"))):
            x = np.array([rows[i][key] for i in idx])
            axes[0, c].plot(x, _column(rows, idx, "median_ise"), "o-", color=f"C{k}",
                            label=form)
            axes[1, c].plot(x, 100 * _column(rows, idx, "failure_rate"), "o-",
                            color=f"C{k}", label=form)
    for c, label in enumerate(("camera frame rate (Hz), latency 0 ms",
                               f"camera latency (ms), {latency_rate:g} Hz")):
        _log_if_positive(axes[0, c], *[line.get_ydata() for line in axes[0, c].lines])
        axes[0, c].set_ylabel("median ISE (px² s)")
        axes[1, c].set_ylim(-4, 104)
        axes[1, c].set_ylabel("failed runs (%)")
        axes[1, c].set_xlabel(label)
        for ax in axes[:, c]:
            x = np.concatenate([line.get_xdata() for line in ax.lines]) if ax.lines else []
            if c == 0 and len(x) and np.all(np.asarray(x) > 0):
                ax.set_xscale("log")
            ax.grid(alpha=0.3)
            if ax.lines:
                ax.legend(fontsize=7, title="control_update", title_fontsize=7)
    fig.suptitle(title, fontsize=10)
    return fig
