"""The controller comparison (``sweeps/compare_controllers.py``): the paper's adaptive law
against the controllers of docs/model.md §12 (:mod:`jaxvs.model.baselines`) at several object
speeds, in the paper's ideal loop and on realistic hardware (§11), over one Monte Carlo sample
of plants (common random numbers).

The five controllers are instances of the controller interface (:class:`jaxvs.Controller`):
``baselines.CONTROLLER_PRESETS[name](sc)`` replaces the scenario's law by one. A
:class:`Comparison` is one study: the controllers of one static structure (a family,
:func:`families`: laws of one class and tree structure, whose gains are array leaves, run in
one compiled program: the four parameter presets of the paper's law; IBVS is another) ×
speeds × plants in one setting. The realistic setting's digital controller may run under several
update forms (``Scenario.control_update``, static, §11): each form is a setting of its own
(``realistic`` for ``rk4``, ``realistic-FORM`` otherwise), on the same plants.

Reports (:func:`entry`): per controller, setting and speed the ISE (px² s), the max image
error after the transient (px), the min obstacle clearance (m), the peak torque (N m) and the
final parameter error over the runs that did not fail (§8), the failure rate and classes.
"""

from __future__ import annotations

import dataclasses
import typing
import math
from pathlib import Path

import numpy as np

if typing.TYPE_CHECKING:
    from ..sim.scenario import Scenario

from ..errors import StudyError

CONTROLLERS = ("adaptive", "known_dynamics", "fixed_model", "no_sigma_mod", "ibvs")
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


@dataclasses.dataclass
class Comparison:
    """One study: the controllers of one static structure x speeds x plants in one setting.

    Run ``i = (c * n_speeds + s) * runs + j`` is controller ``controllers[c]`` at speed
    ``speeds[s]`` (rad/s, ``path.omega``) with plant sample ``j`` of
    :func:`jaxvs.studies.plant_model` (drawn from ``fold_in(PRNGKey(seed), j)``, so the same
    plant for every controller, speed and setting). ``base`` is the setting's nominal
    scenario; it is what the step check replaces (``dt / F``)."""

    base: Scenario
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

        from .monte_carlo import plant_model

        c, s, j = self.decode(indices)
        batch = plant_model().sample(self.base, jax.random.PRNGKey(self.seed), j)
        speeds = np.asarray(self.speeds, np.float64)[s]
        batch = batch.replace(path=batch.path.replace(omega=speeds))
        variants = [law_scenario(name, batch) for name in self.controllers]
        if len(variants) == 1:
            return variants[0]
        rows = np.arange(c.size)
        return jax.tree_util.tree_map(
            lambda *leaves: np.stack([np.asarray(a, np.float64) for a in leaves])[c, rows],
            *variants)

    def config(self):
        from ..sim.scenario import scenario_to_dict
        from .monte_carlo import plant_model

        return {"study": "compare_controllers", "setting": self.setting,
                "family": self.family, "controllers": list(self.controllers),
                "speeds": [float(w) for w in self.speeds], "plants": int(self.runs),
                "seed": int(self.seed), "noise_seed": int(self.seed) + 1,
                "plant_model": plant_model().describe(), "overrides": list(self.overrides),
                "base": scenario_to_dict(self.base)}


def law_scenario(name, sc):
    """``sc`` with the controller ``name`` of :data:`CONTROLLERS`
    (:data:`jaxvs.model.baselines.CONTROLLER_PRESETS`): its law an instance of the controller
    interface (validated with the batch: ``Scenario.controller`` must be a
    :class:`jaxvs.Controller`)."""
    from ..model import baselines

    return baselines.CONTROLLER_PRESETS[name](sc)


def families(base, controllers=CONTROLLERS):
    """``{family name: controllers}`` of the names ``controllers`` on the scenario ``base``:
    the controllers whose laws (:func:`law_scenario`) have one class and tree structure (one
    compiled program), in :data:`CONTROLLERS` order; a family of several is named after its
    first member of :data:`CONTROLLERS` (``adaptive-family``: the paper's law and its three
    parameter presets), a single controller by its name (``ibvs``)."""
    import jax

    groups = {}
    for name in CONTROLLERS:
        law = law_scenario(name, base).controller
        groups.setdefault((type(law), jax.tree_util.tree_structure(law)), []).append(name)
    out = {}
    for members in groups.values():
        family = members[0] if len(members) == 1 else f"{members[0]}-family"
        chosen = tuple(c for c in members if c in controllers)
        if chosen:
            out[family] = chosen
    return out


# --- options ------------------------------------------------------------------------------

def parse_speeds(text):
    """Object speeds (rad/s) from ``"w1,w2,..."``: finite, > 0, distinct; sorted. A
    :class:`~jaxvs.StudyError` names ``--speeds``."""
    try:
        speeds = [float(x) for x in text.split(",") if x.strip()]
    except ValueError:
        raise StudyError(f"--speeds must be comma-separated numbers (rad/s), got "
                         f"{text!r}") from None
    if not speeds or any(not (math.isfinite(w) and w > 0) for w in speeds):
        raise StudyError(f"--speeds must be finite numbers > 0 (rad/s), got {text!r}")
    if len({f"{w:g}" for w in speeds}) != len(speeds):
        raise StudyError(f"--speeds must be distinct, got {text!r}")
    return tuple(sorted(speeds))


def parse_override(text):
    """``(settings it applies to, field, value, text)`` from ``[SETTING:]FIELD=VALUE``
    (``--set``): a dotted array field of the scenario (one value, broadcast, or one per
    component; ``diag:`` sets a square matrix's diagonal) or a static field of
    :data:`STATIC_SETTABLE`. A :class:`~jaxvs.StudyError` names what is wrong. A field's
    older names are accepted
    (:data:`jaxvs.sim.fields.ALIASES`: ``gains.K`` is ``controller.K``) and the canonical
    name is returned."""
    from ..sim.fields import canonical
    from ..sim.scenario import FIELD_SHAPES

    head, eq, value = text.partition("=")
    setting, colon, field = head.rpartition(":")
    field = field.strip()
    if field in FIELD_SHAPES or canonical(field) in FIELD_SHAPES:
        field = canonical(field)
    if not eq or not field:
        raise StudyError(f"--set takes [SETTING:]FIELD=VALUE, got {text!r}")
    if colon and setting not in SETTINGS:
        raise StudyError(f"--set: setting must be one of {', '.join(SETTINGS)}, got {setting!r}")
    if field == "path.omega" or field in ("dt", "duration", "dtype", "controller"):
        raise StudyError(f"--set {field}: set by --speeds / --dt / --duration / --dtype / the "
                         f"controller")
    if field == "control_update":
        raise StudyError("--set control_update: set by --control-updates (the update forms "
                         "of the realistic setting)")
    if field in STATIC_SETTABLE:
        try:
            v = STATIC_SETTABLE[field](value)
        except ValueError:
            raise StudyError(f"--set {field} takes a {STATIC_SETTABLE[field].__name__}, got "
                             f"{value!r}") from None
    elif field in FIELD_SHAPES:
        shape = FIELD_SHAPES[field]
        diag = value.startswith("diag:")
        if diag and (len(shape) != 2 or shape[0] != shape[1]):
            raise StudyError(f"--set {field}=diag:...: {field} is not a square matrix (shape "
                             f"{shape})")
        try:
            vals = np.array([float(x) for x in value.removeprefix("diag:").split(",")],
                            np.float64)
        except ValueError:
            raise StudyError(f"--set {field} takes comma-separated numbers, got "
                             f"{value!r}") from None
        size = shape[0] if diag else int(np.prod(shape))
        if vals.size not in (1, size):
            raise StudyError(f"--set {field} takes 1 or {size} values"
                             f"{' (diagonal)' if diag else ''} (shape {shape}), got {vals.size}")
        v = np.broadcast_to(vals if vals.size > 1 else vals[0], (size,)).copy()
        v = np.diag(v) if diag else v.reshape(shape)
    else:
        raise StudyError(f"--set: unknown field {field!r}; a dotted array field of Scenario "
                         f"(e.g. sensor.latency, gains.b0, controller.K, actuator.tau_max) or "
                         f"one of "
                         f"{', '.join(STATIC_SETTABLE)}")
    return (setting,) if colon else SETTINGS, field, v, text.strip()


def setting_name(setting, form="rk4"):
    """The name of a setting under an update form: ``realistic`` (``rk4``),
    ``realistic-FORM`` otherwise; ``ideal`` has no digital controller."""
    return setting if setting == "ideal" or form == "rk4" else f"{setting}-{form}"


def base_scenario(setting, overrides=(), *, task=None, control_update=None, **changes):
    """The nominal scenario of ``setting`` (``"ideal"``: ``task``, default
    :func:`jaxvs.paper_scenario`; ``"realistic"``: the same task on the realistic hardware,
    :func:`jaxvs.presets.hardware_scenario`; ``changes``: ``duration``, ``dt``, ``dtype``) with
    the ``overrides`` (:func:`parse_override`) that apply to it and the update form
    ``control_update`` (realistic only). Returns ``(scenario, texts of the overrides
    applied)``; validated."""
    from ..presets import control_update as set_update, hardware_scenario
    from ..sim.fields import set_leaf
    from ..sim.scenario import paper_scenario, validate

    task = task or paper_scenario
    sc = task(**changes) if setting == "ideal" else hardware_scenario(task, **changes)
    done = []
    for settings, field, value, text in overrides:
        if setting in settings:
            sc = (sc.replace(**{field: value}) if field in STATIC_SETTABLE
                  else set_leaf(sc, field, value))
            done.append(text)
    if control_update is not None and setting != "ideal":
        sc = set_update(sc, control_update, "--control-updates")
    validate(sc)
    return sc, tuple(done)


def make_studies(*, settings, controllers, speeds, runs, seed, overrides=(),
                 control_updates=("rk4",), task=None, **changes):
    """``[(folder name, Comparison)]`` in run order: per setting (the realistic one once per
    update form of ``control_updates``) and family, with every base validated."""
    out = []
    for setting in settings:
        for form in (control_updates if setting != "ideal" else ("rk4",)):
            base, done = base_scenario(setting, overrides, task=task,
                                       control_update=None if form == "rk4" else form,
                                       **changes)
            name = setting_name(setting, form)
            for family, ctrls in families(base, controllers).items():
                out.append((f"{name}-{family}",
                            Comparison(base, ctrls, speeds, runs, seed, name, family, done)))
    return out


def chunk_of(n_runs, max_chunk):
    """Equal chunks of at most ``max_chunk`` runs (a smaller last chunk could need another
    compiled batch size)."""
    return -(-n_runs // -(-n_runs // max_chunk))


def check_before_running(plan, out, *, chunk, check_step=0, resume=False, overwrite=False):
    """Validate every batch (and the step-check scenario at ``dt / check_step``) on every
    process, and the output folders ``out/NAME`` on process 0 (told to every process:
    :func:`~jaxvs.studies.engine.check_saved_study`, as every study will check its own), before
    any simulation; a bad one raises with the reason (:class:`~jaxvs.StudyError`,
    :class:`~jaxvs.ScenarioError`)."""
    from .._io import check_out_dir
    from ..sim.batch import validate_batch
    from .engine import check_saved_study, on_main, saved_config

    for name, st in plan:
        size = chunk_of(st.n_runs, chunk)
        for s in range(0, st.n_runs, size):
            idx = np.arange(s, min(s + size, st.n_runs))
            validate_batch(st.build(idx), idx)
        if check_step:
            try:
                validate_batch(st.build(np.arange(min(st.n_runs, size))).replace(
                    dt=st.base.dt / check_step))
            except ValueError as exc:
                raise StudyError(f"--check-step {check_step}: the re-check at "
                                 f"dt/{check_step} is not a valid scenario ({name}): "
                                 f"{exc}") from exc

    def folders():
        for name, st in plan:
            folder = check_out_dir(Path(out) / name, "--out")
            check_saved_study(folder, saved_config(st.config(), st.n_runs,
                                                   chunk_of(st.n_runs, chunk)),
                              resume=resume, overwrite=overwrite)
        return None, {}

    on_main(folders)


def run_comparison(plan, out, *, chunk, resume=False, overwrite=False, max_chunks=None,
                   progress=True, executor=None):
    """Run every study of ``plan`` (:func:`make_studies`), each resumable in ``out/NAME``,
    sharing one ``max_chunks`` budget; pixel noise keyed by the run's index in its study
    (noise seed ``seed + 1``); ``executor``: the chunks as tasks of an executor
    (:func:`~jaxvs.studies.run_study`). Returns ``{name: StudyResult}``."""
    from .engine import run_study

    results, budget = {}, max_chunks
    for name, st in plan:
        res = run_study(st.build, st.n_runs, chunk=chunk_of(st.n_runs, chunk),
                        config=st.config(), out_dir=Path(out) / name, resume=resume,
                        overwrite=overwrite, max_chunks=budget, noise_seed=st.seed + 1,
                        progress=progress, desc=name, executor=executor)
        if budget is not None:
            budget = max(0, budget - res.chunks_run)
        results[name] = res
    return results


# --- reports ------------------------------------------------------------------------------

def _stat(v, p):
    x = float(np.percentile(v, p))
    return x if math.isfinite(x) else None


def entry(metrics, failures, sel, zone_margin):
    """The figures of the runs ``sel`` (bool mask) of one controller, setting and speed
    (module docstring); ``None`` for a metric with no run that did not fail."""
    from ..sim.status import describe_status
    from .failures import FAILURE_CLASSES
    from .reports import zone_entered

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


def description(name):
    """The controller preset's docstring in one line."""
    from ..model import baselines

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


def write_comparison(out, plan, results, checks, *, controllers, speeds, settings, config,
                     title, zone_margin, plots=True, info=None, seed=0) -> list:
    """The files of the comparison in the folder ``out``: ``summary.json`` (per controller,
    setting and speed: :func:`entry`; the studies; ``config``; ``info`` as ``run_info``),
    ``runs.csv`` (every run, in the order setting, controller, speed, plant) and, with
    ``plots``, ``compare_controllers.png`` (:func:`jaxvs.plots.compare.comparison_figure`).
    ``results``, ``checks``: ``{name: StudyResult}``, ``{name: Failures}`` of the ``plan``'s
    studies; ``settings``: the setting names in order. Returns the lines to print."""
    from .._version import __version__
    from .._io import savefig, write_json, write_text
    from ..sim.rollout import METRIC_NAMES
    from ..sim.status import describe_status
    from .axes import get_field
    from .reports import table_csv

    out = Path(out)
    per_controller = {c: {"description": description(c)} for c in controllers}
    table, studies_info = {}, {}
    for name, st in plan:
        res, failures = results[name], checks[name]
        m = res.metrics
        c, s, j = st.decode(np.arange(st.n_runs))
        for ci, ctrl in enumerate(st.controllers):
            per = per_controller[ctrl].setdefault(st.setting, {})
            for si, w in enumerate(st.speeds):
                per[f"{w:g}"] = entry(m, failures, (c == ci) & (s == si), zone_margin)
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
                        [list(settings).index(x) for x in rows["setting"]]))
    write_text(out / "runs.csv", table_csv({k: v[order] for k, v in rows.items()}))
    files = ["summary.json", "runs.csv"] + [f"{name}/" for name, _ in plan]
    if plots:
        from ..plots.compare import comparison_figure

        savefig(comparison_figure(per_controller, speeds, settings, title=title),
                out / "compare_controllers.png", dpi=110)
        files.append("compare_controllers.png")
    write_json(out / "summary.json", {
        "study": "compare_controllers", "seed": seed, "version": __version__,
        "config": config, "controllers": per_controller, "studies": studies_info,
        "files": files, "run_info": info})
    return [table_text(per_controller, speeds, settings)]
