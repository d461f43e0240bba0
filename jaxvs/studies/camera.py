"""The camera study (``sweeps/camera_study.py``): how the paper's controller degrades with the
camera's frame rate and latency (docs/model.md §11), over a Monte Carlo sample, with a
digital controller.

Every grid point (frame rate Hz, latency s) runs the same Monte Carlo sample (common random
numbers: the same plants at every point). Frame rate and latency are array leaves, so all
points run in one compiled program per chunk (a :class:`~jaxvs.studies.GainGrid` in ``zip``
mode); the digital controller's update form (``Scenario.control_update``, static, §11) is a
study of its own per form, on the same plants. Frame periods and latencies must be whole
numbers of control periods (:func:`check_timing`).

Rows (:func:`point_rows`): per point the median and 95th percentile of ISE (px² s), of the
max image error after the transient (px) and of the peak torque (N m) over the runs that did
not fail (a failed run's metrics stop at its failure, §8.5), the failure rate, reasons and
classes, and the nominal plant's run.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np

from ..errors import StudyError
from ..sim import fields as _fields
from .grid import GainGrid, grid_points

AXES = ("sensor.frame_rate", "sensor.latency")
HARDWARE = ("ideal", "realistic")
PLANT_MODEL_TEXT = ("true plant: m1, m2, lc1, lc2, I1, I2 each uniform ±20 % (times --spread), "
                    "tip payload uniform [0, 1] kg; everything else nominal (the controller's "
                    "prior theta_hat0 = 0.6 theta)")


def period_problem(control_period, dt, duration):
    """The message when ``control_period`` (s) is not a whole multiple of ``dt`` (s) or does
    not divide ``duration`` (s) (the controller ticks every ``control_period / dt`` plant
    steps), else ``None``."""
    from ..sim.validation import _whole

    tc = control_period
    if not _whole(tc, dt):
        k = tc / dt
        near = sorted({max(1, math.floor(k)), max(1, math.ceil(k))})
        return (f"{tc:g} s ({tc * 1e3:g} ms) is not a whole multiple of --dt ({dt:g} s = "
                f"{dt * 1e3:g} ms); give a multiple of --dt (e.g. "
                f"{' or '.join(f'{n * dt:g}' for n in near)}) or another --dt")
    if not _whole(duration, tc):
        return f"{tc:g} s does not divide --duration ({duration:g} s) into whole control periods"
    return None


def check_timing(frame_rates, latencies_ms, control_period):
    """Raise :class:`~jaxvs.StudyError` naming a frame period (``frame_rates`` Hz) or a
    latency (``latencies_ms`` ms) that is not a whole number of control periods (s), with a
    frame rate that is, before anything is built."""
    tc = control_period
    for f in frame_rates:
        if f <= 0:
            raise StudyError(f"--frame-rates must be > 0 Hz, got {f:g}")
        k = 1.0 / (f * tc)
        if abs(k - round(k)) > 1e-6 * k or round(k) < 1:
            n = max(1, round(k))
            raise StudyError(
                f"frame rate {f:g} Hz: its period 1/{f:g} s = {1e3 / f:.4g} ms is not a whole "
                f"number of control periods ({tc * 1e3:g} ms); use {1.0 / (n * tc):.6g} Hz "
                f"({n * tc * 1e3:g} ms frames), or a --control-period that divides it")
    for lat in latencies_ms:
        if lat < 0:
            raise StudyError(f"--latencies must be >= 0 ms, got {lat:g}")
        k = lat * 1e-3 / tc
        if abs(k - round(k)) > 1e-6 * max(k, 1):
            raise StudyError(f"latency {lat:g} ms is not a whole number of control periods "
                             f"({tc * 1e3:g} ms)")


def check_latencies(frame_rates, latencies_ms, duration, grid="cross", latency_rate=50.0):
    """Raise :class:`~jaxvs.StudyError` naming ``--latencies`` when a latency (ms) is not
    shorter than the run (``duration``, s: a frame arrives a latency after it is taken, so
    the controller would see only the frame of t = 0), or when a point of the grid
    (:func:`camera_points`) needs a latency buffer (:func:`frames_in_flight`) of more than
    :data:`jaxvs.sim.validation.MAX_FRAME_BUFFER` frames; before anything is built."""
    from ..sim.validation import MAX_FRAME_BUFFER

    for lat in latencies_ms:
        if lat * 1e-3 >= duration:
            raise StudyError(
                f"--latencies: a latency of {lat:g} ms is not shorter than the run (--duration "
                f"{duration:g} s): a frame arrives a latency after it is taken, so the "
                f"controller would see only the frame of t = 0; give latencies in [0, "
                f"{duration * 1e3:g}) ms")
    f, lat = camera_points(frame_rates, latencies_ms, grid, latency_rate)
    need = np.ceil(lat * f - 1e-9) + 1
    if need.size and need.max() > MAX_FRAME_BUFFER:
        k = int(np.argmax(need))
        raise StudyError(
            f"--latencies: a latency of {lat[k] * 1e3:g} ms at {f[k]:g} Hz needs a latency "
            f"buffer of ceil(latency x frame rate) + 1 = {int(need[k])} frames, more than the "
            f"{MAX_FRAME_BUFFER} a scenario may hold (Scenario.frame_buffer: the buffer is "
            f"unrolled in the compiled program, which grows with it); lower the latencies or "
            f"the frame rates")


def camera_points(frame_rates, latencies_ms, grid="cross", latency_rate=50.0):
    """``(frame rates (n,) Hz, latencies (n,) s)`` of the grid without duplicates:
    ``"cross"``: the frame rates at zero latency, then the latencies at ``latency_rate`` Hz;
    ``"product"``: every pair (:func:`jaxvs.studies.grid_points`)."""
    if grid not in ("cross", "product"):
        raise StudyError(f"grid must be 'cross' or 'product', got {grid!r}")
    axes = {AXES[0]: np.asarray(frame_rates, np.float64),
            AXES[1]: np.asarray(latencies_ms, np.float64) * 1e-3}
    pts = grid_points(axes, "product" if grid == "product" else "one_at_a_time",
                      center={AXES[0]: latency_rate, AXES[1]: 0.0}, unique=True)
    return pts[AXES[0]], pts[AXES[1]]


def frames_in_flight(frame_rate, latency):
    """Frames the latency buffer must hold: ``ceil(latency * frame_rate) + 1`` (the largest
    over the points)."""
    return int(np.max(np.ceil(np.asarray(latency) * np.asarray(frame_rate) - 1e-9) + 1))


def frame_buffer(frame_rates, latencies, hardware="realistic"):
    """The latency buffer (frames) of the study: enough for every grid point
    (:func:`frames_in_flight` of ``frame_rates`` Hz, ``latencies`` s) and for the hardware's
    own camera timing (``realistic``: 50 Hz, 20 ms), which the base scenario is validated
    with before the points replace it."""
    from ..sim.scenario import paper_scenario, realistic_scenario

    own = (realistic_scenario().sensor if hardware == "realistic"
           else paper_scenario().sensor)
    return max(frames_in_flight(frame_rates, latencies),
               frames_in_flight(own.frame_rate, own.latency))


def base_scenario(hardware="realistic", *, task=None, control_period=1e-3, frame_buffer=4,
                  pixel_noise=None, gains_file=None, control_update=None, **changes):
    """The nominal scenario of the study (frame rate and latency are set per point):
    ``task`` (default :func:`jaxvs.paper_scenario`, with ``changes``: ``duration``, ``dt``,
    ``dtype``) with a digital controller of period ``control_period`` (s) and a latency
    buffer of ``frame_buffer`` frames, on the realistic preset's hardware
    (``hardware="realistic"``, :func:`jaxvs.presets.hardware_scenario`) or the paper's ideal loop
    (``"ideal"``: only the camera timing changes); ``pixel_noise`` (px, None: the hardware's),
    ``gains_file`` (a JSON file of gains, :func:`jaxvs.studies.axes.read_gains`; None: the
    task's gains),
    ``control_update`` (None: ``"rk4"``). Validated."""
    from ..presets import control_update as set_update, hardware_scenario
    from ..sim.scenario import paper_scenario, validate
    from .axes import read_gains

    if hardware not in HARDWARE:
        raise StudyError(f"hardware must be one of {HARDWARE}, got {hardware!r}")
    task = task or paper_scenario
    common = dict(changes, control_period=control_period, frame_buffer=frame_buffer)
    base = hardware_scenario(task, **common) if hardware == "realistic" else task(**common)
    if pixel_noise is not None:
        base = base.replace(sensor=base.sensor.replace(pixel_noise=float(pixel_noise)))
    if gains_file is not None:
        base = read_gains(gains_file, base)
    if control_update is not None:
        base = set_update(base, control_update, "--control-updates")
    return validate(base)


def sample_model(kind="plant", spread=1.0):
    """The Monte Carlo sample: ``"plant"`` (:func:`jaxvs.studies.plant_model`) or
    ``"default"`` (:func:`jaxvs.studies.default_model`)."""
    from .monte_carlo import default_model, plant_model

    if kind not in ("plant", "default"):
        raise StudyError(f"model must be 'plant' or 'default', got {kind!r}")
    return default_model(spread) if kind == "default" else plant_model(float(spread))


def model_text(kind):
    """The sample of ``kind`` in words (for the summary)."""
    from .monte_carlo import default_model_text

    return PLANT_MODEL_TEXT if kind == "plant" else default_model_text()


def run_camera_study(base, frame_rates, latencies, model, runs, *, seed=0, chunk=192,
                     out_dir=None, resume=False, overwrite=False, max_chunks=None,
                     progress=True, executor=None):
    """Run the grid (points ``frame_rates`` (n,) Hz, ``latencies`` (n,) s, zipped) over
    ``runs`` plants of ``model`` (the same at every point) and the nominal plant at every
    point (the same compiled program); ``executor``: the chunks as tasks of an executor
    (:func:`~jaxvs.studies.run_study`). Returns ``(grid, result, nominal metrics)``."""
    from .engine import run_study
    from .grid import gain_grid

    axes = {AXES[0]: np.asarray(frame_rates, np.float64),
            AXES[1]: np.asarray(latencies, np.float64)}
    grid, res = gain_grid(base, axes, mode="zip", model=model, mc_runs=runs, seed=seed,
                          chunk=chunk, out_dir=out_dir, resume=resume, overwrite=overwrite,
                          max_chunks=max_chunks, progress=progress, executor=executor)
    if not res.complete:
        return grid, res, None
    nominal_grid = GainGrid(base, axes, mode="zip")
    nominal = run_study(nominal_grid.build, nominal_grid.n_runs, chunk=chunk,
                        noise_seed=seed + 1, progress=False, desc="nominal",
                        executor=executor)
    return grid, res, nominal.metrics


# The gains by their short names (the law's and the filters', jaxvs.sim.fields.ALIASES): what
# the study's summary names.
GAIN_NAMES = ("Lambda", "K", "Gamma", "L", "Mm", "Bb", "Kk", "b0", "b1")


def gain_values(sc) -> dict:
    """``{short name: value}`` of the gains of :data:`GAIN_NAMES` that ``sc`` has (the law's
    ``controller.*``, the filters' ``gains.*``), as lists."""
    shapes = _fields.shapes(sc)
    return {k: np.asarray(_fields.get(sc, k)).tolist() for k in GAIN_NAMES
            if _fields.canonical(k) in shapes}


def _num(x):
    x = float(x)
    return x if math.isfinite(x) else None


def point_rows(grid, res, nominal, failures) -> list:
    """One row per grid point (module docstring): statistics over the point's Monte Carlo
    runs (``res``: the study's result, ``failures``: its
    :class:`~jaxvs.studies.Failures`) and the nominal plant's run (``nominal``: metrics
    ``{name: (n_points,)}``)."""
    from ..sim.status import describe_status
    from .failures import FAILURE_CLASSES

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


def rows_csv(rows, lead=None) -> dict:
    """The rows as CSV columns (reasons and classes as count columns); ``lead``:
    ``{column: value}`` columns first (e.g. the update form)."""
    from ..sim.status import Status
    from .failures import FAILURE_CLASSES

    cols = {k: [v] * len(rows) for k, v in (lead or {}).items()}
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


def write_summary(out, rows, *, base, result, failures, hardware, control_period,
                  frame_buffer, gains_file, model, spread, runs, seed, grid_kind, latency_rate,
                  frame_rates, latencies_ms, zone_margin, check_step, files,
                  info=None) -> dict:
    """Write ``summary.json`` of one update form's study (the ``rows``, the study's config,
    the sample, the grid, every run's failures; ``info`` as ``run_info``) into the folder
    ``out``; returns it."""
    from .._io import write_json
    from .reports import summarize

    all_runs = summarize(result.metrics, zone_margin=zone_margin, failures=failures)
    summary = {
        "study": "camera_study", "hardware": hardware,
        "control_period_s": control_period, "frame_buffer": frame_buffer,
        "control_update": base.control_update,
        "pixel_noise_px": float(base.sensor.pixel_noise),
        "gains": {k: v for k, v in gain_values(base).items() if k not in ("Gamma", "L")},
        "gains_file": None if gains_file is None else str(gains_file),
        "sample": {"model": model, "spread": spread, "description": model_text(model),
                   "runs_per_point": runs, "seed": seed, "common_random_numbers": True},
        "grid": grid_kind, "latency_rate_hz": latency_rate,
        "frame_rates_hz": frame_rates, "latencies_ms": latencies_ms,
        "statistics": "median and 95th percentile over the point's runs that did not fail "
                      "(a failed run's metrics stop at its failure); max_err over t >= 2 s",
        "rows": rows, "config": result.config, "step_check_factor": check_step,
        "all_runs": {k: all_runs[k] for k in ("n_runs", "n_diverged", "frac_diverged",
                                              "diverged_reasons")}
        | {"failure_classes": all_runs.get("failure_classes")},
        "files": files, "run_info": info}
    write_json(Path(out) / "summary.json", summary)
    return summary


def write_forms(out, rows, summaries, *, latency_rate, plots=True, info=None):
    """The files that put the update forms side by side in the folder ``out``:
    ``summary.json`` (``{"forms": {form: its summary}}``, the same plants),
    ``camera_study.csv`` (every form's rows, a ``control_update`` column first) and, with
    ``plots``, ``camera_study_forms.png`` (:func:`jaxvs.plots.camera.forms_figure`).
    ``rows``, ``summaries``: ``{form: ...}``."""
    from .._io import savefig, write_json, write_text
    from ..plots import camera as camera_plots
    from .reports import table_csv

    out = Path(out)
    cols = {}
    for form, r in rows.items():
        for k, v in rows_csv(r, lead={"control_update": form}).items():
            cols.setdefault(k, []).extend(v)
    write_text(out / "camera_study.csv", table_csv(cols))
    files = ["summary.json", "camera_study.csv"] + [f"{form}/" for form in rows]
    if plots:
        first = next(iter(summaries.values()))
        title = (f"{first['hardware']} hardware, update forms of the digital controller, "
                 f"{first['sample']['runs_per_point']} plants per point (the same plants)")
        savefig(camera_plots.forms_figure(rows, latency_rate, title),
                out / "camera_study_forms.png", dpi=110)
        files.append("camera_study_forms.png")
    write_json(out / "summary.json", {
        "study": "camera_study", "control_updates": list(rows),
        "common_random_numbers": "the same plants and pixel noise for every form",
        "forms": {form: {k: v for k, v in s.items() if k != "run_info"}
                  for form, s in summaries.items()},
        "files": files, "run_info": info})


def write_form(out, rows, grid, result, failures, *, title, latency_rate, product,
               plots=True) -> list:
    """``camera_study.csv`` (the rows), ``runs.csv`` (every run with its point, sample,
    frame rate and latency) and, with ``plots``, ``camera_study.png`` and (``product``
    grids) ``camera_study_heatmap.png`` of one update form's study in the folder ``out``;
    returns the file names (with ``summary.json`` and ``study_config.json``)."""
    from .._io import savefig, write_text
    from ..plots import camera as camera_plots
    from .reports import runs_table, table_csv

    out = Path(out)
    write_text(out / "camera_study.csv", table_csv(rows_csv(rows)))
    runs = runs_table(result, failures=failures)
    p, j = np.divmod(runs["run"], grid.runs_per_point)
    runs = {"run": runs.pop("run"), "point": p, "sample": j,
            "frame_rate_hz": grid.points[AXES[0]][p],
            "latency_ms": 1e3 * grid.points[AXES[1]][p], **runs}
    write_text(out / "runs.csv", table_csv(runs))
    files = ["summary.json", "camera_study.csv", "runs.csv", "study_config.json"]
    if plots:
        savefig(camera_plots.camera_figure(rows, latency_rate, title), out / "camera_study.png",
                dpi=110)
        files.append("camera_study.png")
        if product:
            savefig(camera_plots.camera_heatmap(rows, title), out / "camera_study_heatmap.png",
                    dpi=110)
            files.append("camera_study_heatmap.png")
    return files


def table_lines(rows) -> list:
    """The printed table of one study's rows."""
    lines = [f"{'frame Hz':>9} {'lat ms':>7} {'failed':>7} {'med ISE':>10} {'p95 ISE':>10} "
             f"{'med maxe':>9} {'nominal':>10}"]
    for r in rows:
        fmt = lambda v, w, s: f"{v:{w}{s}}" if v is not None else f"{'-':>{w}}"  # noqa: E731
        lines.append(f"{r['frame_rate_hz']:9g} {r['latency_ms']:7g} "
                     f"{100 * r['failure_rate']:6.1f}% {fmt(r['median_ise'], 10, '.4g')} "
                     f"{fmt(r['p95_ise'], 10, '.4g')} {fmt(r['median_max_err'], 9, '.3g')} "
                     f"{r['nominal']['status'][:10]:>10}")
    return lines
