#!/usr/bin/env python
"""Compare the paper's adaptive law with the controllers of docs/model.md §12 (jaxvs.model.baselines).

Every controller (adaptive, known_dynamics, fixed_model, no_sigma_mod, ibvs) runs at every
object speed (path.omega, --speeds) in two settings, the paper's ideal loop
(paper_scenario) and the realistic one (realistic_scenario: 1 kHz digital controller, 50 Hz
camera with 20 ms latency, 0.5 px noise, quantised 640 x 480 image, torque limits, joint
friction), over a Monte Carlo sample of --runs plants: m1, m2, lc1, lc2, I1, I2 each uniform
+-20 % and a tip payload uniform in [0, 1] kg. Plant j is the same sample for every
controller, speed and setting (common random numbers); everything else is the nominal
scenario, so the controller's prior theta_hat(0) = 0.6 theta of the nominal plant (the true
plant's theta for known_dynamics). Pixel noise (realistic) is keyed by the run's index in its
study (noise seed --seed + 1).

Runs last 30 s by default (--duration): the object enters the obstacle's r-zone at
5.1 rad of its circle, i.e. after 20 s at 0.25 rad/s, so shorter runs would leave the
slowest speed without an obstacle pass.

One study (jaxvs.studies.run_study) per static structure, each resumable in its own
subfolder of --out: ideal-adaptive-family (the four parameter presets in one compiled
program), ideal-ibvs, realistic-adaptive-family, realistic-ibvs. Failed runs are re-run at
dt/F (--check-step, pixel noise keyed as in the study) and classed
(jaxvs.studies.failures). With --distributed every process runs every study and step check;
process 0 alone writes.

Writes into --out: summary.json ("controllers": per controller, per setting, per speed:
ISE and max error after the transient (median, p95), min clearance (min, median), peak
torque (median, p95), over the runs that did not fail; failure rate, step-checked
controller-divergence rate, failure classes and reasons; config, seed, version, run_info),
runs.csv (every run), compare_controllers.png, and the four study folders.

    python sweeps/compare_controllers.py --runs 16 --out results/compare
    python sweeps/compare_controllers.py --out results/compare --resume        # after Ctrl-C
    python sweeps/compare_controllers.py --settings realistic --set realistic:sensor.latency=0
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import (add_common_args, check_args, fail, integer, prepare_out,  # noqa: E402
                     require_complete, script_errors, start)

CONTROLLERS = ("adaptive", "known_dynamics", "fixed_model", "no_sigma_mod", "ibvs")
# The static structures: the four parameter presets share one compiled program.
FAMILIES = {"adaptive-family": ("adaptive", "known_dynamics", "fixed_model", "no_sigma_mod"),
            "ibvs": ("ibvs",)}
SETTINGS = ("ideal", "realistic")
DEFAULT_SPEEDS = (0.25, 0.5, 1.05, 2.0, 4.0)
PLANT_FIELDS = ("plant.m1", "plant.m2", "plant.lc1", "plant.lc2", "plant.I1", "plant.I2",
                "plant.payload")
PLANT_MODEL_TEXT = ("true plant only: m1, m2, lc1, lc2, I1, I2 each uniform +-20 % of the "
                    "nominal value, tip payload uniform in [0, 1] kg; plant j (run index) is "
                    "the same sample for every controller, speed and setting")
STATIC_SETTABLE = {"frame_buffer": int, "force_mode": str, "integrator": str,
                   "control_period": float}
# Statistics reported per metric (over the runs that did not fail): (name, percentile).
STATS = {"ise": (("median", 50), ("p95", 95)), "max_err": (("median", 50), ("p95", 95)),
         "min_clearance": (("min", 0), ("median", 50)), "max_tau": (("median", 50), ("p95", 95)),
         "param_error": (("median", 50), ("p95", 95))}
DEFAULT_DURATION = 30.0  # s: the slowest default speed (0.25 rad/s) meets the obstacle at 20-24 s


def plant_model():
    """The plant-only uncertainty model (module docstring)."""
    from jaxvs.studies.uncertainty import Uniform, UncertaintyModel

    d = {f: Uniform(20) for f in PLANT_FIELDS[:-1]}
    d["plant.payload"] = Uniform(low=0.0, high=1.0)
    return UncertaintyModel(d)


@dataclasses.dataclass
class Comparison:
    """One study: the controllers of one static structure x speeds x plants in one setting.

    Run ``i = (c * n_speeds + s) * runs + j`` is controller ``controllers[c]`` at speed
    ``speeds[s]`` with plant sample ``j`` (drawn from ``fold_in(PRNGKey(seed), j)``, so the
    same plant for every controller and speed). ``base`` is the setting's nominal scenario;
    it is what the step check replaces (``dt / F``)."""

    base: object
    controllers: tuple
    speeds: tuple
    runs: int
    seed: int
    setting: str
    family: str
    overrides: tuple = ()

    @property
    def n_runs(self):
        return len(self.controllers) * len(self.speeds) * self.runs

    def decode(self, indices):
        """``(controller, speed, plant)`` index arrays of study runs ``indices``."""
        i = np.asarray(indices, np.int64).reshape(-1)
        r, s = self.runs, len(self.speeds)
        return i // (s * r), (i // r) % s, i % r

    def build(self, indices):
        import jax

        from jaxvs.model import baselines

        c, s, j = self.decode(indices)
        batch = plant_model().sample(self.base, jax.random.PRNGKey(self.seed), j)
        speeds = np.asarray(self.speeds, np.float64)[s]
        batch = batch.replace(path=batch.path.replace(omega=speeds))
        variants = [baselines.CONTROLLER_PRESETS[name](batch) for name in self.controllers]
        if len(variants) == 1:
            return variants[0]
        rows = np.arange(c.size)
        return jax.tree_util.tree_map(
            lambda *leaves: np.stack([np.asarray(a, np.float64) for a in leaves])[c, rows],
            *variants)

    def config(self):
        from jaxvs.sim.scenario import scenario_to_dict

        return {"study": "compare_controllers", "setting": self.setting,
                "family": self.family, "controllers": list(self.controllers),
                "speeds": [float(w) for w in self.speeds], "plants": int(self.runs),
                "seed": int(self.seed), "noise_seed": int(self.seed) + 1,
                "plant_model": plant_model().describe(), "overrides": list(self.overrides),
                "base": scenario_to_dict(self.base)}


# --- options ------------------------------------------------------------------------------

def build_parser():
    p = argparse.ArgumentParser(prog="compare_controllers.py",
                                description=__doc__.split("\n\n")[0],
                                epilog=__doc__.split("\n\n", 1)[1],
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    add_common_args(p, default_out="results/compare_controllers", default_chunk=200)
    p.set_defaults(duration=DEFAULT_DURATION)
    for a in p._actions:
        if a.dest == "duration":
            a.help = (f"simulated time per run, s (default: {DEFAULT_DURATION:g} s, so that "
                      f"the slowest default speed, 0.25 rad/s, also passes the obstacle's "
                      f"r-zone, at 20-24 s; the paper's runs are 20 s)")
    p.add_argument("--runs", type=integer(1), default=16,
                   help="plants of the Monte Carlo sample (runs per controller, speed and "
                        "setting) (default: %(default)s)")
    p.add_argument("--speeds", default=",".join(f"{w:g}" for w in DEFAULT_SPEEDS),
                   help="comma-separated object speeds path.omega, rad/s (default: "
                        "%(default)s)")
    p.add_argument("--controllers", default=",".join(CONTROLLERS),
                   help="comma-separated subset of the controllers (default: all five)")
    p.add_argument("--settings", default=",".join(SETTINGS),
                   help="comma-separated subset of ideal, realistic (default: both)")
    p.add_argument("--set", action="append", default=[], metavar="[SETTING:]FIELD=VALUE",
                   dest="overrides",
                   help="replace a field of the base scenario of both settings (or of SETTING "
                        "only), e.g. realistic:sensor.latency=0, gains.K=200,0,0,200 or "
                        "gains.L=diag:0.5 (one value, broadcast, or one per component; diag: "
                        "sets a square matrix's diagonal); repeatable; to check an "
                        "explanation by switching its cause off")
    return p


def parse(argv=None):
    p = build_parser()
    args = p.parse_args(argv)
    check_args(p, args)  # --duration/--dt, the distributed options
    return args


def _names(text, allowed, what):
    names = [x.strip() for x in text.split(",") if x.strip()]
    bad = [x for x in names if x not in allowed]
    if not names or bad or len(set(names)) != len(names):
        fail(f"--{what} must be a comma-separated list of distinct names from "
             f"{', '.join(allowed)}, got {text!r}")
    return tuple(x for x in allowed if x in names)


def _speeds(text):
    try:
        speeds = [float(x) for x in text.split(",") if x.strip()]
    except ValueError:
        fail(f"--speeds must be comma-separated numbers (rad/s), got {text!r}")
    if not speeds or any(not (math.isfinite(w) and w > 0) for w in speeds):
        fail(f"--speeds must be finite numbers > 0 (rad/s), got {text!r}")
    if len({f"{w:g}" for w in speeds}) != len(speeds):
        fail(f"--speeds must be distinct, got {text!r}")
    return tuple(sorted(speeds))


def _override(text, settings):
    """``(settings it applies to, field, value)`` from ``[SETTING:]FIELD=VALUE``."""
    from jaxvs.sim.scenario import FIELD_SHAPES

    head, eq, value = text.partition("=")
    setting, colon, field = head.rpartition(":")
    field = field.strip()
    if not eq or not field:
        fail(f"--set takes [SETTING:]FIELD=VALUE, got {text!r}")
    if colon and setting not in SETTINGS:
        fail(f"--set: setting must be one of {', '.join(SETTINGS)}, got {setting!r}")
    if field == "path.omega" or field in ("dt", "duration", "dtype", "controller"):
        fail(f"--set {field}: set by --speeds / --dt / --duration / --dtype / the controller")
    if field in STATIC_SETTABLE:
        try:
            v = STATIC_SETTABLE[field](value)
        except ValueError:
            fail(f"--set {field} takes a {STATIC_SETTABLE[field].__name__}, got {value!r}")
    elif field in FIELD_SHAPES:
        shape = FIELD_SHAPES[field]
        diag = value.startswith("diag:")
        if diag and (len(shape) != 2 or shape[0] != shape[1]):
            fail(f"--set {field}=diag:...: {field} is not a square matrix (shape {shape})")
        try:
            vals = np.array([float(x) for x in value.removeprefix("diag:").split(",")],
                            np.float64)
        except ValueError:
            fail(f"--set {field} takes comma-separated numbers, got {value!r}")
        size = shape[0] if diag else int(np.prod(shape))
        if vals.size not in (1, size):
            fail(f"--set {field} takes 1 or {size} values{' (diagonal)' if diag else ''} "
                 f"(shape {shape}), got {vals.size}")
        v = np.broadcast_to(vals if vals.size > 1 else vals[0], (size,)).copy()
        v = np.diag(v) if diag else v.reshape(shape)
    else:
        fail(f"--set: unknown field {field!r}; a dotted array field of Scenario (e.g. "
             f"sensor.latency, gains.b0, actuator.tau_max) or one of "
             f"{', '.join(STATIC_SETTABLE)}")
    return (setting,) if colon else SETTINGS, field, v, text.strip()


def check_options(args):
    """The lists and overrides (the other options are checked while parsing): exit 2 on the
    first bad one, before any JAX work."""
    args.speed_list = _speeds(args.speeds)
    args.controller_list = _names(args.controllers, CONTROLLERS, "controllers")
    args.setting_list = _names(args.settings, SETTINGS, "settings")
    args.override_list = [_override(t, SETTINGS) for t in args.overrides]


def base_scenario(setting, args):
    """The nominal scenario of a setting with the ``--set`` overrides."""
    import jaxvs
    from jaxvs.studies.uncertainty import set_field

    make = jaxvs.paper_scenario if setting == "ideal" else jaxvs.realistic_scenario
    sc = make(duration=args.duration, dt=args.dt, dtype=args.dtype)
    done = []
    for settings, field, value, text in args.override_list:
        if setting in settings:
            sc = (sc.replace(**{field: value}) if field in STATIC_SETTABLE
                  else set_field(sc, field, value))
            done.append(text)
    jaxvs.validate(sc)
    return sc, tuple(done)


def make_studies(args):
    """``[(folder name, Comparison)]`` in run order, every base validated."""
    out = []
    for setting in args.setting_list:
        base, done = base_scenario(setting, args)
        for family, members in FAMILIES.items():
            ctrls = tuple(c for c in members if c in args.controller_list)
            if ctrls:
                out.append((f"{setting}-{family}",
                            Comparison(base, ctrls, args.speed_list, args.runs, args.seed,
                                       setting, family, done)))
    return out


def chunk_of(n_runs, max_chunk):
    """Equal chunks of at most ``max_chunk`` runs (a smaller last chunk could need another
    compiled batch size)."""
    return -(-n_runs // -(-n_runs // max_chunk))


def check_before_running(args, plan):
    """Validate every batch (and the step-check scenario) on every process, and the output
    folders on process 0 (told to every process), before any simulation; a bad one raises
    with the reason (exit 2)."""
    from jaxvs._io import _jsonable, check_out_dir
    from jaxvs.sim.batch import validate_batch
    from jaxvs.errors import StudyError
    from jaxvs.studies import numerics, on_main

    for name, st in plan:
        chunk = chunk_of(st.n_runs, args.chunk)
        for s in range(0, st.n_runs, chunk):
            idx = np.arange(s, min(s + chunk, st.n_runs))
            validate_batch(st.build(idx), idx)
        if args.check_step:
            try:
                validate_batch(st.build(np.arange(min(st.n_runs, chunk))).replace(
                    dt=args.dt / args.check_step))
            except ValueError as exc:
                raise StudyError(f"--check-step {args.check_step}: the re-check at "
                                 f"dt/{args.check_step} is not a valid scenario ({name}): "
                                 f"{exc}") from exc

    def folders():
        out = Path(args.out)
        for name, st in plan:
            folder = check_out_dir(out / name, "--out")
            chunks = list((folder / "chunks").glob("chunk_*.npz"))
            cfg_path = folder / "study_config.json"
            if args.resume and cfg_path.exists():
                want = _jsonable({**st.config(), "n_runs": st.n_runs,  # as run_study saves it
                                  "chunk": chunk_of(st.n_runs, args.chunk),
                                  "numerics": numerics()})
                try:
                    saved = json.loads(cfg_path.read_text())
                except (OSError, ValueError) as exc:
                    raise StudyError(f"cannot resume in {folder}: {cfg_path} is unreadable "
                                     f"({exc}); use another --out, or --overwrite to start "
                                     f"over") from exc
                if saved != want:
                    diff = (sorted(k for k in set(saved) | set(want)
                                   if saved.get(k) != want.get(k))
                            if isinstance(saved, dict) else ["(all)"])
                    raise StudyError(f"cannot resume in {folder}: the saved study config "
                                     f"differs in {diff}; use the same settings or another "
                                     f"--out")
            elif chunks and not args.overwrite:
                raise StudyError(f"{folder} already holds {len(chunks)} chunk files of a "
                                 f"study; pass --resume to continue it or --overwrite to "
                                 f"start over")
        return None, {}

    on_main(folders)


# --- reports ------------------------------------------------------------------------------

def _stat(v, p):
    x = float(np.percentile(v, p))
    return x if math.isfinite(x) else None


def entry(metrics, failures, sel, zone_margin):
    """The figures of the runs ``sel`` (bool mask) of one controller, setting and speed."""
    from jaxvs.sim.status import describe_status
    from jaxvs.studies import FAILURE_CLASSES, zone_entered

    status = np.asarray(metrics["status"])[sel]
    ok = status == 0
    n = int(sel.sum())
    classes = failures.classes[sel]
    out = {"n_runs": n, "n_ok": int(ok.sum()), "failure_rate": float(1 - ok.mean()),
           "controller_divergence_rate": (float(np.mean(classes == "controller_divergence"))
                                          if failures.factor else None),
           "failure_classes": {c: int(np.sum(classes == c)) for c in FAILURE_CLASSES},
           "failure_reasons": {describe_status(c): int(k) for c, k in
                               zip(*np.unique(status[~ok], return_counts=True))},
           "frac_zone_entered": (float(np.mean(zone_entered(
               {k: np.asarray(v)[sel][ok] for k, v in metrics.items()}, zone_margin)))
               if ok.any() else None)}
    for k, stats in STATS.items():
        v = np.asarray(metrics[k], np.float64)[sel][ok]
        out[k] = {name: _stat(v, p) for name, p in stats} if v.size else None
    tf = np.asarray(metrics["t_fail"], np.float64)[sel][~ok]
    out["t_fail_median"] = float(np.median(tf)) if tf.size else None
    return out


def _description(name):
    from jaxvs.model import baselines

    return " ".join(baselines.CONTROLLER_PRESETS[name].__doc__.split())


def table_text(controllers, speeds, settings):
    """The printed table: per setting, median ISE and the failure rate per speed."""
    lines = []
    for setting in settings:
        lines.append(f"{setting}: median ISE (px² s) / median max|e| after the transient (px) "
                     f"/ runs failed")
        lines.append(f"{'controller':<16}" + "".join(f"{'w=' + f'{w:g}':>24}" for w in speeds))
        for name, per in controllers.items():
            if setting not in per:
                continue
            cells = []
            for w in speeds:
                e = per[setting][f"{w:g}"]
                ise = f"{e['ise']['median']:.4g}" if e["ise"] else "-"
                me = (f"{e['max_err']['median']:.3g}" if e["max_err"] and
                      e["max_err"]["median"] is not None else "-")
                cells.append(f"{ise} / {me} / {e['failure_rate']:.0%}")
            lines.append(f"{name:<16}" + "".join(f"{c:>24}" for c in cells))
        lines.append("")
    return "\n".join(lines)


def main(argv=None):
    args = parse(argv)
    check_options(args)
    is_main = start(args)

    import jaxvs
    from jaxvs import studies
    from jaxvs._io import run_info, savefig, write_json, write_text
    from jaxvs.sim.rollout import METRIC_NAMES
    from jaxvs.sim.scenario import scenario_to_dict
    from jaxvs.sim.status import describe_status
    from jaxvs.studies.uncertainty import get_field

    t0 = time.perf_counter()
    with script_errors(args):
        plan = make_studies(args)
        out = prepare_out(args)
        check_before_running(args, plan)
        results = {}
        budget = args.max_chunks
        for name, st in plan:
            res = studies.run_study(
                st.build, st.n_runs, chunk=chunk_of(st.n_runs, args.chunk),
                config=st.config(), out_dir=out / name, resume=args.resume,
                overwrite=args.overwrite, max_chunks=budget, noise_seed=args.seed + 1,
                progress=not args.no_progress, desc=name)
            if budget is not None:
                budget = max(0, budget - res.chunks_run)
            results[name] = res
        for res in results.values():
            require_complete(res)
        # Every process takes part in the step checks (studies over every device); process 0
        # alone writes. The re-runs at dt/F draw the pixel noise of the study's own runs.
        t1 = time.perf_counter()
        checks = {name: studies.check_failures(st, results[name], factor=args.check_step,
                                               chunk=args.chunk,
                                               progress=not args.no_progress and is_main)
                  for name, st in plan}
        t_check = time.perf_counter() - t1
    if not is_main:
        return 0

    controllers = {c: {"description": _description(c)} for c in args.controller_list}
    table = {}
    studies_info = {}
    for name, st in plan:
        res = results[name]
        m = res.metrics
        failures = checks[name]
        c, s, j = st.decode(np.arange(st.n_runs))
        for ci, ctrl in enumerate(st.controllers):
            per = controllers[ctrl].setdefault(st.setting, {})
            for si, w in enumerate(st.speeds):
                per[f"{w:g}"] = entry(m, failures, (c == ci) & (s == si), args.zone_margin)
        batch = st.build(np.arange(st.n_runs))
        cols = {"setting": np.full(st.n_runs, st.setting),
                "controller": np.asarray(st.controllers)[c],
                "speed": np.asarray(st.speeds, np.float64)[s], "run": j,
                "study": np.full(st.n_runs, name), "study_run": np.arange(st.n_runs)}
        cols.update({f: np.asarray(get_field(batch, f), np.float64) for f in PLANT_FIELDS})
        cols.update({k: m[k] for k in METRIC_NAMES})
        cols["reason"] = np.array([describe_status(x) for x in m["status"]])
        cols["failure_class"] = failures.classes
        cols["fine_status"] = failures.fine_status()
        for k, v in cols.items():
            table.setdefault(k, []).append(np.asarray(v))
        studies_info[name] = {"setting": st.setting, "controllers": list(st.controllers),
                              "n_runs": st.n_runs, "chunk": res.config["chunk"],
                              "overrides": list(st.overrides),
                              "step_checked_runs": int(failures.checked.size),
                              "timings": {**res.timings, "chunks_loaded": res.chunks_loaded,
                                          "chunks_run": res.chunks_run}}
    # Rows in the order setting, controller, speed, plant (as the studies run them).
    rows = {k: np.concatenate(v) for k, v in table.items()}
    order = np.lexsort((rows["run"], rows["speed"],
                        [CONTROLLERS.index(x) for x in rows["controller"]],
                        [SETTINGS.index(x) for x in rows["setting"]]))
    write_text(out / "runs.csv", studies.table_csv({k: v[order] for k, v in rows.items()}))

    files = ["summary.json", "runs.csv"] + [f"{name}/" for name, _ in plan]
    if not args.no_plots:
        from jaxvs.plots.compare import comparison_figure

        fig = comparison_figure(controllers, args.speed_list, args.setting_list,
                                title=f"{args.runs} plants per point, {args.duration:g} s runs"
                                f"{', with ' + '; '.join(args.overrides) if args.overrides else ''}"
                                f" (median solid, p95 dotted, over runs that did not fail)")
        savefig(fig, out / "compare_controllers.png", dpi=110)
        files.append("compare_controllers.png")

    info = run_info()
    info["command"] = " ".join(["python", "sweeps/compare_controllers.py", *sys.argv[1:]])
    info["timings"] = {"studies_s": t1 - t0, "step_check_s": t_check,
                       "wall_s": time.perf_counter() - t0}
    config = {"runs": args.runs, "speeds": list(args.speed_list),
              "controllers": list(args.controller_list), "settings": list(args.setting_list),
              "duration_s": args.duration, "dt_s": args.dt, "dtype": args.dtype,
              "check_step": args.check_step, "zone_margin_m": args.zone_margin,
              "overrides": list(args.overrides), "plant_model": PLANT_MODEL_TEXT,
              "noise": f"pixel noise keyed by the run's index in its study, noise seed "
                       f"{args.seed + 1} (run_study's noise_seed)",
              "base_scenarios": {st.setting: scenario_to_dict(st.base) for _, st in plan},
              "statistics": "over the runs that did not fail (status 0); failure_rate: "
                            "runs that failed at dt; controller_divergence_rate: runs that "
                            "still fail at dt/check_step"}
    write_json(out / "summary.json", {
        "study": "compare_controllers", "seed": args.seed, "version": jaxvs.__version__,
        "config": config, "controllers": controllers, "studies": studies_info,
        "files": files, "run_info": info})
    print(table_text(controllers, args.speed_list, args.setting_list))
    print(f"wrote {out} in {time.perf_counter() - t0:.1f} s")
    return 0


if __name__ == "__main__":
    sys.exit(main())
