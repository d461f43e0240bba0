"""The figure of the controller comparison (``sweeps/compare_controllers.py``): error and
failure rate against the object's speed, one line per controller, one column per setting
(ideal, realistic). Made with ``matplotlib.figure.Figure`` (no pyplot, no backend choice at
import); save it with :func:`jaxvs._io.savefig`."""

from __future__ import annotations

import numpy as np

from . import figure

ROWS = (("ise", "median ISE ∫|e|² dt (px² s)", True),
        ("max_err", "median max |e| after the transient (px)", True),
        ("failure_rate", "runs failed at dt (fraction)", False))
STYLE = {"adaptive": dict(color="C0", marker="o"),
         "known_dynamics": dict(color="C2", marker="s"),
         "fixed_model": dict(color="C1", marker="^"),
         "no_sigma_mod": dict(color="C4", marker="v", ls="--"),
         "ibvs": dict(color="C3", marker="D")}


def _value(entry, key, stat):
    v = entry.get(key)
    if isinstance(v, dict):
        v = v.get(stat)
    return np.nan if v is None else float(v)


def comparison_figure(controllers: dict, speeds, settings, title=None):
    """Error and failure rate against object speed.

    ``controllers``: ``summary.json``'s ``{name: {setting: {speed key: entry}}}`` where an
    entry has ``ise`` and ``max_err`` ``{"median", "p95"}`` (``None`` when every run failed)
    and ``failure_rate``; ``speeds`` (rad/s) in the order of the speed keys; ``settings``:
    the column names. The median is the solid line, the 95th percentile (over the runs that
    did not fail) the faint dotted one; a controller with no surviving run at a speed has no
    point there.
    """
    from matplotlib.ticker import NullLocator

    speeds = [float(w) for w in speeds]
    fig = figure(figsize=(5.2 * len(settings), 9.5), layout="constrained")
    axes = fig.subplots(len(ROWS), len(settings), squeeze=False, sharex=True)
    for col, setting in enumerate(settings):
        for row, (key, label, log) in enumerate(ROWS):
            ax = axes[row, col]
            drawn = []
            for name, per in controllers.items():
                if setting not in per:
                    continue
                entries = [per[setting][f"{w:g}"] for w in speeds]
                style = {"ls": "-", **STYLE.get(name, {})}
                if key == "failure_rate":
                    y = [_value(e, key, None) for e in entries]
                    ax.plot(speeds, y, label=name, ms=5, **style)
                    continue
                med = [_value(e, key, "median") for e in entries]
                p95 = [_value(e, key, "p95") for e in entries]
                ax.plot(speeds, med, label=name, ms=5, **style)
                ax.plot(speeds, p95, color=style["color"], ls=":", lw=1, alpha=0.6)
                drawn += med + p95
            ax.set_xscale("log")
            positive = np.asarray(drawn, np.float64)
            if log and np.any(np.isfinite(positive) & (positive > 0)):
                ax.set_yscale("log")
            elif log:  # nothing to draw (every run failed, or none outlasted the transient)
                ax.text(0.5, 0.5, "no value", transform=ax.transAxes, ha="center",
                        color="0.5")
            else:
                ax.set_ylim(-0.03, 1.03)
            ax.xaxis.set_minor_locator(NullLocator())
            ax.set_xticks(speeds, [f"{w:g}" for w in speeds])
            ax.grid(alpha=0.3, which="both")
            if row == 0:
                ax.set_title(setting)
            if row == len(ROWS) - 1:
                ax.set_xlabel("object speed ω (rad/s)")
            if col == 0:
                ax.set_ylabel(label)
    axes[0, 0].legend(fontsize=8, loc="best")
    fig.suptitle(title or "Controllers against object speed (median solid, p95 dotted, over "
                 "the runs that did not fail)")
    return fig
