#!/usr/bin/env python
"""How the paper's controller degrades with the camera's frame rate and latency
(docs/model.md §11), over a Monte Carlo sample, with a digital controller.

Every grid point (frame rate, latency) runs the same Monte Carlo sample (common random
numbers: the same plants at every point). Frame rate and latency are array leaves, so all
points run in one compiled program per chunk (one per control period). Hardware
``realistic`` is the rest of jaxvs.realistic_scenario() (0.5 px noise, quantised 640 x 480 px
image, torque limits, friction); ``ideal`` changes only the camera timing of the paper's loop
(no noise unless --pixel-noise, no quantisation, unbounded image, no torque limits, no
friction). Frame periods and latencies must be whole numbers of control periods: at the
default 1 ms, 30 Hz (33.33 ms) is not; the default grid uses 25 Hz (40 ms) instead, and
--frame-rates 30.303 gives 33 ms frames. The grid is checked before anything is simulated.

Grid (--grid): ``cross`` (default) sweeps the frame rate at zero latency and the latency at
--latency-rate Hz; ``product`` runs every pair (needs a latency buffer of
ceil(latency x frame rate) + 1 frames for every run, which costs time at high frame rates).

Failed runs are re-run at dt/F (--check-step) and classed (jaxvs.studies.failures). Writes
into --out: summary.json (a row per frame rate and latency: median/p95 ISE and max error over
the runs that did not fail, failure rate, reasons and classes, the nominal plant's run;
host/device facts and timings under "run_info"), camera_study.csv (the rows), runs.csv (every
run), camera_study.png (error and failure rate against frame rate at zero latency and against
latency at --latency-rate Hz), camera_study_heatmap.png (--grid product), study_config.json
and chunks/ (resume data).

    python sweeps/camera_study.py --out results/camera                  # 9 points x 64 runs
    python sweeps/camera_study.py --out results/camera_ideal --hardware ideal
    python sweeps/camera_study.py --out results/camera_grid --grid product --runs 32
    python sweeps/camera_study.py --out results/camera_tuned \\
        --gains results/tune_realistic/tuned_gains.json
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import (add_common_args, check_args, fail, integer, nonnegative,  # noqa: E402
                     positive, prepare_out, require_complete, script_errors, start,
                     study_options)

AXES = ("sensor.frame_rate", "sensor.latency")


def _floats(text, what):
    try:
        v = [float(x) for x in text.split(",") if x.strip()]
    except ValueError:
        fail(f"--{what} must be comma-separated numbers, got {text!r}")
    if not v:
        fail(f"--{what} is empty")
    if not all(math.isfinite(x) for x in v):
        fail(f"--{what} must be finite, got {text!r}")
    return v


def build_parser():
    p = argparse.ArgumentParser(prog="camera_study.py", description=__doc__.split("\n\n")[0],
                                epilog=__doc__.split("\n\n", 1)[1],
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    add_common_args(p, default_out="results/camera_study", default_chunk=192)
    p.add_argument("--runs", type=integer(1), default=64,
                   help="Monte Carlo samples per grid point (the same at every point) "
                        "(default: 64)")
    p.add_argument("--frame-rates", default="1000,200,100,50,25",
                   help="camera frame rates, Hz (default: %(default)s)")
    p.add_argument("--latencies", default="0,10,20,40,60",
                   help="camera latencies, ms (default: %(default)s)")
    p.add_argument("--grid", choices=("cross", "product"), default="cross",
                   help="cross: frame rates at zero latency and latencies at --latency-rate; "
                        "product: every pair (default: cross)")
    p.add_argument("--latency-rate", type=positive, default=50.0,
                   help="frame rate of the latency sweep, Hz (default: 50)")
    p.add_argument("--hardware", choices=("ideal", "realistic"), default="realistic",
                   help="the rest of realistic_scenario(), or the paper's ideal loop with only "
                        "the camera timing changed (default: realistic)")
    p.add_argument("--control-period", type=positive, default=1e-3,
                   help="digital controller period, s; a multiple of --dt (default: 1e-3)")
    p.add_argument("--pixel-noise", type=nonnegative, default=None,
                   help="image noise, px std per frame (default: the hardware's, 0.5 px "
                        "realistic, 0 ideal)")
    p.add_argument("--model", choices=("plant", "default"), default="plant",
                   help="Monte Carlo sample: plant (m1, m2, lc1, lc2, I1, I2 uniform ±20 %%, "
                        "tip payload uniform [0, 1] kg) or default (jaxvs.studies."
                        "default_model: also theta_hat0, q0, path, obstacle, camera) "
                        "(default: plant)")
    p.add_argument("--spread", type=nonnegative, default=1.0,
                   help="scale every spread of the sample (default: 1)")
    p.add_argument("--gains", type=Path, default=None,
                   help="JSON file of gains to use instead of the paper's ({name: value or "
                        "diagonal}, e.g. tuned_gains.json of sweeps/tune_realistic.py)")
    return p


def parse(argv=None):
    p = build_parser()
    args = p.parse_args(argv)
    check_args(p, args, [period_problem(args)])  # --duration/--dt, the distributed options
    return args


def period_problem(args):
    """``(bad, message)``: ``--control-period`` must be a whole multiple of ``--dt`` and
    divide ``--duration`` (the controller ticks every ``control_period / dt`` plant steps)."""
    from jaxvs.sim.validation import _whole

    tc, dt = args.control_period, args.dt
    if not _whole(tc, dt):
        k = tc / dt
        near = sorted({max(1, math.floor(k)), max(1, math.ceil(k))})
        return True, (f"argument --control-period: {tc:g} s ({tc * 1e3:g} ms) is not a whole "
                      f"multiple of --dt ({dt:g} s = {dt * 1e3:g} ms); give a multiple of --dt "
                      f"(e.g. {' or '.join(f'{n * dt:g}' for n in near)}) or another --dt")
    if not _whole(args.duration, tc):
        return True, (f"argument --control-period: {tc:g} s does not divide --duration "
                      f"({args.duration:g} s) into whole control periods")
    return False, ""


def grid_points(frame_rates, latencies, grid, latency_rate):
    """``(frame rates (n,) Hz, latencies (n,) s)`` of the grid, without duplicates, in
    order: the frame-rate sweep at zero latency, then the latency sweep (cross)."""
    pts = []
    if grid == "product":
        pts = [(f, lat) for f in frame_rates for lat in latencies]
    else:
        pts = [(f, 0.0) for f in frame_rates] + [(latency_rate, lat) for lat in latencies]
    seen, out = set(), []
    for f, lat in pts:
        if (f, lat) not in seen:
            seen.add((f, lat))
            out.append((f, lat))
    f, lat = np.array(out, np.float64).T
    return f, lat * 1e-3


def frames_in_flight(frame_rate, latency):
    """Frames the latency buffer must hold: ``ceil(latency * frame_rate) + 1``."""
    return int(np.max(np.ceil(np.asarray(latency) * np.asarray(frame_rate) - 1e-9) + 1))


def check_timing(frame_rates, latencies_ms, tc):
    """Name a frame period or latency that is not a whole number of control periods (with a
    frame rate that is), before anything is built."""
    for f in frame_rates:
        if f <= 0:
            fail(f"--frame-rates must be > 0 Hz, got {f:g}")
        k = 1.0 / (f * tc)
        if abs(k - round(k)) > 1e-6 * k or round(k) < 1:
            n = max(1, round(k))
            fail(f"frame rate {f:g} Hz: its period 1/{f:g} s = {1e3 / f:.4g} ms is not a whole "
                 f"number of control periods ({tc * 1e3:g} ms); use {1.0 / (n * tc):.6g} Hz "
                 f"({n * tc * 1e3:g} ms frames), or a --control-period that divides it")
    for lat in latencies_ms:
        if lat < 0:
            fail(f"--latencies must be >= 0 ms, got {lat:g}")
        k = lat * 1e-3 / tc
        if abs(k - round(k)) > 1e-6 * max(k, 1):
            fail(f"latency {lat:g} ms is not a whole number of control periods "
                 f"({tc * 1e3:g} ms)")


def load_gains(path, base_gains):
    """Gains from a JSON file ``{name: value or diagonal}`` (or ``{"tuned": {...}}``)."""
    from jaxvs.studies.axes import GAIN_SHAPES, set_diagonal

    try:
        data = json.loads(Path(path).read_text())
    except (OSError, ValueError) as exc:
        fail(f"--gains: cannot read {path}: {exc}")
    if isinstance(data, dict) and isinstance(data.get("tuned"), dict):
        data = data["tuned"]
    if not isinstance(data, dict) or not data:
        fail(f"--gains: {path} must hold a JSON object {{gain: value}}")
    g = base_gains
    for name, v in data.items():
        if name not in GAIN_SHAPES:
            fail(f"--gains: unknown gain {name!r} in {path}; gains are {', '.join(GAIN_SHAPES)}")
        a = np.asarray(v, np.float64)
        if a.shape == GAIN_SHAPES[name]:
            g = g.replace(**{name: a})
        else:
            try:
                g = set_diagonal(g, name, a)
            except ValueError:
                fail(f"--gains: {name} has shape {a.shape}; give {GAIN_SHAPES[name]} or its "
                     f"diagonal")
    return g


def build_base(args, frame_buffer):
    """The nominal scenario of the study (frame rate and latency are set per point)."""
    import jaxvs

    common = dict(duration=args.duration, dt=args.dt, dtype=args.dtype,
                  control_period=args.control_period, frame_buffer=frame_buffer)
    if args.hardware == "realistic":
        base = jaxvs.realistic_scenario(**common)
    else:
        base = jaxvs.paper_scenario(**common)
    if args.pixel_noise is not None:
        base = base.replace(sensor=base.sensor.replace(pixel_noise=float(args.pixel_noise)))
    if args.gains is not None:
        base = base.replace(gains=load_gains(args.gains, base.gains))
    return jaxvs.validate(base)


def sample_model(kind, spread):
    from jaxvs.studies import default_model
    from jaxvs.studies.uncertainty import Uniform, UncertaintyModel

    if kind == "default":
        return default_model(spread)
    s = float(spread)
    d = {f"plant.{k}": Uniform(20 * s) for k in ("m1", "m2", "lc1", "lc2", "I1", "I2")}
    d["plant.payload"] = Uniform(low=0.0, high=1.0 * s)
    return UncertaintyModel(d)


def _num(x):
    x = float(x)
    return x if math.isfinite(x) else None


def point_rows(grid, res, nominal, failures):
    """One row per grid point: statistics over the point's Monte Carlo runs."""
    from jaxvs import describe_status
    from jaxvs.studies import FAILURE_CLASSES

    n, k = grid.n_points, grid.runs_per_point
    m = {name: np.asarray(v).reshape(n, k) for name, v in res.metrics.items()}
    classes = failures.classes.reshape(n, k)
    rows = []
    for p in range(n):
        status = m["status"][p]
        ok = status == 0
        row = {"point": p, "frame_rate_hz": float(grid.points[AXES[0]][p]),
               "frame_period_ms": 1e3 / float(grid.points[AXES[0]][p]),
               "latency_ms": 1e3 * float(grid.points[AXES[1]][p]),
               "n_runs": int(k), "n_failed": int((~ok).sum()),
               "failure_rate": float((~ok).mean())}
        for name in ("ise", "max_err", "max_tau"):
            v = m[name][p][ok].astype(np.float64)
            v = v[np.isfinite(v)]
            row[f"median_{name}"] = _num(np.median(v)) if v.size else None
            row[f"p95_{name}"] = _num(np.percentile(v, 95)) if v.size else None
        v = m["max_err"][p][ok]
        row["max_max_err"] = _num(np.nanmax(v)) if v.size and np.isfinite(v).any() else None
        tf = m["t_fail"][p][~ok]
        row["median_t_fail"] = _num(np.median(tf)) if tf.size else None
        row["failure_reasons"] = {describe_status(c): int(cnt) for c, cnt in
                                  zip(*np.unique(status[~ok], return_counts=True))}
        row["failure_classes"] = {c: int((classes[p] == c).sum()) for c in FAILURE_CLASSES}
        nm = {name: float(np.asarray(v)[p]) for name, v in nominal.items()}
        row["nominal"] = {"status": describe_status(int(nm["status"])),
                          "t_fail": _num(nm["t_fail"]), "ise": _num(nm["ise"]),
                          "max_err": _num(nm["max_err"]), "max_tau": _num(nm["max_tau"])}
        rows.append(row)
    return rows


def rows_csv(rows):
    """The rows as CSV columns (reasons and classes as count columns)."""
    from jaxvs import Status
    from jaxvs.studies import FAILURE_CLASSES

    cols = {}
    scalar = [k for k in rows[0] if not isinstance(rows[0][k], dict)]
    for k in scalar:
        cols[k] = [r[k] if r[k] is not None else float("nan") for r in rows]
    for s in Status:  # failures by reason bit (a run may set several)
        cols[f"n_{s.name.lower()}"] = [
            sum(c for text, c in r["failure_reasons"].items() if s.message in text) for r in rows]
    for c in FAILURE_CLASSES:
        cols[f"n_{c}"] = [r["failure_classes"][c] for r in rows]
    for k in ("status", "t_fail", "ise", "max_err"):
        cols[f"nominal_{k}"] = [r["nominal"][k] if r["nominal"][k] is not None else float("nan")
                                for r in rows]
    return cols


def sweeps_of(rows, latency_rate):
    """Row indices of the frame-rate sweep (latency 0, by frame rate) and of the latency
    sweep (at ``latency_rate`` Hz, by latency)."""
    fr = sorted((r["frame_rate_hz"], i) for i, r in enumerate(rows) if r["latency_ms"] == 0)
    lat = sorted((r["latency_ms"], i) for i, r in enumerate(rows)
                 if abs(r["frame_rate_hz"] - latency_rate) < 1e-9)
    return [i for _, i in fr], [i for _, i in lat]


def figure(rows, latency_rate, title):
    """Median/p95 ISE, median/max max error and failure rate against the frame rate (at
    zero latency) and the latency (at ``latency_rate`` Hz)."""
    from jaxvs.plots.studies import _figure

    fr, lat = sweeps_of(rows, latency_rate)
    fig = _figure(figsize=(10, 8.5), layout="constrained")
    axes = fig.subplots(3, 2, squeeze=False, sharex="col")
    cols = [(fr, "frame_rate_hz", "camera frame rate (Hz), latency 0 ms", True),
            (lat, "latency_ms", f"camera latency (ms), {latency_rate:g} Hz", False)]
    nan = float("nan")
    for c, (idx, key, label, logx) in enumerate(cols):
        x = np.array([rows[i][key] for i in idx])
        get = lambda k: np.array([nan if rows[i][k] is None  # noqa: E731
                                  else rows[i][k] for i in idx])
        nom_failed = np.array([rows[i]["nominal"]["status"] != "ok" for i in idx], bool)
        # A failed run's metrics stop at its failure: the nominal is drawn where it ran through.
        nom = lambda k: np.array([nan if rows[i]["nominal"][k] is None or f  # noqa: E731
                                  else rows[i]["nominal"][k] for i, f in zip(idx, nom_failed)])
        ax = axes[0, c]
        ax.plot(x, get("median_ise"), "o-", label="median (runs that did not fail)")
        ax.plot(x, get("p95_ise"), "s--", label="95th percentile")
        ax.plot(x, nom("ise"), "kx", label="nominal plant (where it did not fail)")
        _log_if_positive(ax, get("median_ise"), get("p95_ise"), nom("ise"))
        ax.set_ylabel("ISE (px² s)")
        ax = axes[1, c]
        ax.plot(x, get("median_max_err"), "o-", label="median")
        ax.plot(x, get("max_max_err"), "s--", label="worst")
        ax.plot(x, nom("max_err"), "kx", label="nominal plant (where it did not fail)")
        _log_if_positive(ax, get("median_max_err"), get("max_max_err"), nom("max_err"))
        ax.set_ylabel("max |e| after 2 s (px)")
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


def _log_if_positive(ax, *values):
    """Log y axis when the plotted values include a positive finite one."""
    v = np.concatenate([np.ravel(a) for a in values])
    if np.any(np.isfinite(v) & (v > 0)):
        ax.set_yscale("log")


def heatmap(rows, title):
    """Failure rate and median ISE over a product grid of frame rate x latency."""
    from jaxvs.plots.studies import _figure

    fs = sorted({r["frame_rate_hz"] for r in rows})
    ls = sorted({r["latency_ms"] for r in rows})
    F = np.full((len(ls), len(fs)), np.nan)
    ISE = np.full_like(F, np.nan)
    for r in rows:
        i, j = ls.index(r["latency_ms"]), fs.index(r["frame_rate_hz"])
        F[i, j] = 100 * r["failure_rate"]
        ISE[i, j] = np.nan if r["median_ise"] is None else np.log10(r["median_ise"])
    fig = _figure(figsize=(11, 4.5), layout="constrained")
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


def main(argv=None):
    args = parse(argv)
    frame_rates = _floats(args.frame_rates, "frame-rates")
    latencies_ms = _floats(args.latencies, "latencies")
    check_timing(frame_rates + [args.latency_rate], latencies_ms, args.control_period)
    is_main = start(args)

    from jaxvs import studies
    from jaxvs._io import run_info, savefig, write_json, write_text

    t0 = time.perf_counter()
    with script_errors(args):
        f, lat = grid_points(frame_rates, latencies_ms, args.grid, args.latency_rate)
        fb = frames_in_flight(f, lat)
        base = build_base(args, fb)
        model = sample_model(args.model, args.spread)
        axes = {AXES[0]: f, AXES[1]: lat}
        out = prepare_out(args)
        grid, res = studies.gain_grid(base, axes, mode="zip", model=model, mc_runs=args.runs,
                                      **study_options(args))
        require_complete(res)
        # The nominal plant at every point (the same compiled program as the sample's).
        nominal_grid = studies.GainGrid(base, axes, mode="zip")
        nominal = studies.run_study(nominal_grid.build, nominal_grid.n_runs, chunk=args.chunk,
                                    noise_seed=args.seed + 1, progress=False, desc="nominal")
        # Every process takes part in the step check (a study over every device); process 0
        # alone writes.
        failures = studies.check_failures(grid, res, factor=args.check_step, chunk=args.chunk,
                                          progress=not args.no_progress and is_main)
    if not is_main:
        return 0

    rows = point_rows(grid, res, nominal.metrics, failures)
    write_text(out / "camera_study.csv", studies.table_csv(rows_csv(rows)))
    runs = studies.runs_table(res, failures=failures)
    p, j = np.divmod(runs["run"], grid.runs_per_point)
    runs = {"run": runs.pop("run"), "point": p, "sample": j,
            "frame_rate_hz": f[p], "latency_ms": 1e3 * lat[p], **runs}
    write_text(out / "runs.csv", studies.table_csv(runs))
    files = ["summary.json", "camera_study.csv", "runs.csv", "study_config.json"]
    title = (f"{args.hardware} hardware, control period {args.control_period * 1e3:g} ms, "
             f"{args.runs} plants per point ({args.model} sample), {args.duration:g} s"
             + (f", gains {args.gains.name}" if args.gains else ", paper gains"))
    if not args.no_plots:
        savefig(figure(rows, args.latency_rate, title), out / "camera_study.png", dpi=110)
        files.append("camera_study.png")
        if args.grid == "product":
            savefig(heatmap(rows, title), out / "camera_study_heatmap.png", dpi=110)
            files.append("camera_study_heatmap.png")

    info = run_info()
    info["command"] = " ".join(["python", "sweeps/camera_study.py",
                                *(sys.argv[1:] if argv is None else argv)])
    info["timings"] = {**res.timings, "wall_s": time.perf_counter() - t0,
                       "chunks_loaded": res.chunks_loaded, "chunks_run": res.chunks_run}
    all_runs = studies.summarize(res.metrics, zone_margin=args.zone_margin, failures=failures)
    write_json(out / "summary.json", {
        "study": "camera_study", "hardware": args.hardware,
        "control_period_s": args.control_period, "frame_buffer": fb,
        "pixel_noise_px": float(base.sensor.pixel_noise),
        "gains": {k: np.asarray(getattr(base.gains, k)).tolist()
                  for k in ("Lambda", "K", "Mm", "Bb", "Kk", "b0", "b1")},
        "gains_file": None if args.gains is None else str(args.gains),
        "sample": {"model": args.model, "spread": args.spread,
                   "description": model_text(args.model), "runs_per_point": args.runs,
                   "seed": args.seed, "common_random_numbers": True},
        "grid": args.grid, "latency_rate_hz": args.latency_rate,
        "frame_rates_hz": frame_rates, "latencies_ms": latencies_ms,
        "statistics": "median and 95th percentile over the point's runs that did not fail "
                      "(a failed run's metrics stop at its failure); max_err over t >= 2 s",
        "rows": rows, "config": res.config, "step_check_factor": args.check_step,
        "all_runs": {k: all_runs[k] for k in ("n_runs", "n_diverged", "frac_diverged",
                                              "diverged_reasons")}
        | {"failure_classes": all_runs.get("failure_classes")},
        "files": files, "run_info": info})
    print(f"{'frame Hz':>9} {'lat ms':>7} {'failed':>7} {'med ISE':>10} {'p95 ISE':>10} "
          f"{'med maxe':>9} {'nominal':>10}")
    for r in rows:
        fmt = lambda v, w, s: f"{v:{w}{s}}" if v is not None else f"{'-':>{w}}"  # noqa: E731
        print(f"{r['frame_rate_hz']:9g} {r['latency_ms']:7g} {100 * r['failure_rate']:6.1f}% "
              f"{fmt(r['median_ise'], 10, '.4g')} {fmt(r['p95_ise'], 10, '.4g')} "
              f"{fmt(r['median_max_err'], 9, '.3g')} {r['nominal']['status'][:10]:>10}")
    print(f"wrote {out} ({time.perf_counter() - t0:.0f} s)")
    return 0


def model_text(kind):
    if kind == "plant":
        return ("true plant: m1, m2, lc1, lc2, I1, I2 each uniform ±20 % (times --spread), tip "
                "payload uniform [0, 1] kg; everything else nominal (the controller's prior "
                "theta_hat0 = 0.6 theta)")
    from jaxvs.studies import default_model

    return " ".join(default_model.__doc__.split("\n\n")[1].split())


if __name__ == "__main__":
    sys.exit(main())
