"""Tuning for the realistic loop (``sweeps/tune_realistic.py``): a staged tuner of growing
horizon, the held-out evaluation of gain sets under each update form of the digital
controller, and the diagnosis of what makes the paper's gains fail.

Stages (:func:`tune_staged`): the paper's gains lose the object out of view at about 2 s on
the realistic preset (docs/model.md §11), so over a horizon past that every run fails, is
masked and gives no gradient; the first stage stops short of it, the next ones (each from
the previous one's best gains) include the obstacle encounter so that the impedance gains
see a gradient. The training batch may be several groups (the same plants under several
update forms, ``Scenario.control_update``): the objective is then the mean over the forms
(:class:`~jaxvs.tuning.BatchObjective`).

Evaluation (:func:`evaluate_sets`, :func:`heldout_table`): each gain set runs the nominal
plant (run 0) and the held-out plants (runs 1..n; pixel noise keyed by the run) over the
evaluation duration, under each update form on the same plants and noise; the objective is
the tuning objective's (weighted ISE of eq. (11)'s image error, effort of eq. (15)'s torque
and the r-zone penalty, §8) with failed runs masked and charged.

Diagnosis (:func:`diagnose`): the nominal run of the paper's gains with one effect of the
hardware switched off at a time (:data:`DIAGNOSES`), and with the filters of the two gain
sets swapped, under an update form.
"""

from __future__ import annotations

import dataclasses
import typing
import math
import time

import numpy as np

from ..studies.axes import with_gains
from .parametrization import recorded_gains

if typing.TYPE_CHECKING:
    from ..sim.scenario import Scenario
    from .parametrization import GainParametrization

DIAGNOSES = ("realistic (reference)", "camera every tick (1 kHz, latency 20 ms)",
             "latency 0 (50 Hz)", "no pixel noise, no quantisation", "no torque limits",
             "no friction", "velocity filter poles at -50 rad/s (b0 2500, b1 100)",
             "the tuned velocity filter (b0, b1) only", "tuned gains with the paper's filter")


def _num(x):
    x = float(x)
    return x if math.isfinite(x) else None


def with_forms(batch, forms):
    """``batch`` (scenarios, batched or not) under each update form of ``forms``
    (docs/model.md §11): a list of batches (groups for :func:`~jaxvs.tuning.tune`) on the
    same plants, each validated (:func:`jaxvs.presets.control_update`)."""
    from ..presets import control_update

    return [control_update(batch, f, f"control_update {f}") for f in forms]


def tune_staged(train, parametrization, objectives, *, iters=40, lr=0.1, schedule="cosine",
                clip=1.0, mode="auto", progress=True, log=None):
    """Tune in stages, one per objective of ``objectives`` (their horizons grow), each stage
    starting from the previous stage's best parameters (:func:`~jaxvs.tuning.tune`; ``train``:
    a batch or groups of batches). Returns ``(result of the last stage, stages, rows)``:
    ``stages`` ``[{"horizon_s", "loss", "n_masked", "best_iter", "mode", "compile_s",
    "run_s", "start", "best", "final"}]``, ``rows`` the ``loss_history.csv`` rows
    ``stage,horizon_s,iter,loss,n_masked,grad_norm,lr``; ``log``: print a line per
    iteration (default: with ``progress``)."""
    from . import training
    from .report import history_rows, progress_log

    stages, rows = [], []
    pz = parametrization
    res = None
    for k, obj in enumerate(objectives):
        res = training.tune(train, parametrization=pz, objective=obj, iters=iters, lr=lr,
                            schedule=schedule, clip=clip, mode=mode, progress=progress,
                            callback=progress_log(f"stage {k + 1} ",
                                                  quiet=not (progress if log is None else log)))
        h = res.history
        rows += history_rows(h, lead=f"{k + 1},{obj.horizon:g},")
        stages.append({"horizon_s": obj.horizon, "loss": h["loss"], "n_masked": h["n_masked"],
                       "best_iter": res.best_iter, "mode": res.mode,
                       "compile_s": res.compile_s, "run_s": res.run_s,
                       "start": pz.gains_dict(pz.init), "best": res.gains,
                       "final": pz.gains_dict(res.final_params)})
        pz = dataclasses.replace(pz, init=res.params)  # the next stage starts from the best
    return res, stages, rows


def evaluate_sets(nominal, held, sets, *, save_every=10, noise_seed=None):
    """Rollouts of each gain set of ``sets`` (``{name: gain set}``, :func:`with_gains`) on
    the nominal scenario
    (run 0) and the held-out plants ``held`` (runs 1..n), the same plants and noise keyed by
    the run from ``noise_seed`` (:func:`jaxvs.studies.simulate_runs`); trajectories every
    ``save_every`` ticks. Returns ``{name: Rollout}`` (NumPy, a leading run axis n + 1)."""
    from ..sim.batch import broadcast, concat, take
    from ..studies.engine import simulate_runs

    plants = concat(broadcast(nominal, 1), held)
    n = int(np.shape(plants.q0)[0])
    out = {}
    for name, g in sets.items():
        batch = with_gains(plants, g)
        out[name] = simulate_runs(lambda idx, b=batch: take(b, np.asarray(idx)), np.arange(n),
                                  save_every=save_every, noise_seed=noise_seed)
    return out


def heldout_table(objective, metrics, n_nominal=1) -> dict:
    """The held-out statistics of one gain set from its runs' metrics (runs ``n_nominal..``:
    held-out plants; run 0: nominal): the objective (failed runs masked and charged), the
    failures and their reasons, median/mean/p95/max/min of ISE (px² s), max error (px), peak
    torque (N m) and min clearance (m) over the runs that did not fail, and the nominal run."""
    from ..sim.status import describe_status
    from .objective import batch_loss

    m = {k: np.asarray(getattr(metrics, k), np.float64) for k in
         ("ise", "effort", "zone_penalty", "max_err", "max_tau", "min_clearance", "status",
          "t_fail")}
    held = {k: v[n_nominal:] for k, v in m.items()}
    ok = held["status"] == 0
    J = sum(objective.metric_terms(held["ise"], held["effort"], held["zone_penalty"]).values())
    valid = ok & np.isfinite(J)
    out = {"objective": float(batch_loss(objective, J, valid, xp=np)),
           "n_heldout": int(ok.size), "n_failed": int((~ok).sum()),
           "failure_reasons": {describe_status(int(c)): int(n) for c, n in
                               zip(*np.unique(held["status"][~ok], return_counts=True))},
           "t_fail": [_num(t) for t in held["t_fail"][~ok]]}
    for k in ("ise", "max_err", "max_tau", "min_clearance"):
        v = held[k][ok]
        v = v[np.isfinite(v)]
        out[k] = (None if not v.size else
                  {"median": float(np.median(v)), "mean": float(v.mean()),
                   "p95": float(np.percentile(v, 95)), "max": float(v.max()),
                   "min": float(v.min())})
    nom = {k: v[0] for k, v in m.items()}
    out["nominal"] = {"status": describe_status(int(nom["status"])),
                      "t_fail": _num(nom["t_fail"]), "ise": _num(nom["ise"]),
                      "max_err": _num(nom["max_err"]), "max_tau": _num(nom["max_tau"]),
                      "min_clearance": _num(nom["min_clearance"])}
    return out


def diagnose(base, paper, tuned, noise_seed, slow=(2500.0, 100.0)):
    """Nominal runs of ``base`` (the realistic preset, under its update form) with the
    paper's gains and one hardware effect off at a time (:data:`DIAGNOSES`: a frame every
    tick, latency 0, no noise or quantisation, no torque limits, no friction, the velocity
    filter slowed to ``slow`` = (b0, b1)), and the two gain sets ``paper``/``tuned``
    (``{dotted name: value}``, :func:`with_gains`) with their filters swapped; one batch,
    one compiled program, every variant on the same noise
    key (run index 0: only the switch differs). Returns ``(rows, timings)``."""
    from ..sim.batch import stack
    from ..sim.status import describe_status
    from ..studies.engine import simulate_runs

    s, a, pl = base.sensor, base.actuator, base.plant
    inf2 = np.array([np.inf, np.inf])
    ref = with_gains(base, paper)
    b0, b1 = "gains.b0", "gains.b1"
    variants = [
        ref,
        ref.replace(sensor=s.replace(frame_rate=1000.0)),
        ref.replace(sensor=s.replace(latency=0.0)),
        ref.replace(sensor=s.replace(pixel_noise=0.0, quantize=0.0)),
        ref.replace(actuator=a.replace(tau_max=inf2)),
        ref.replace(plant=pl.replace(friction_viscous=np.zeros(2),
                                     friction_coulomb=np.zeros(2))),
        with_gains(ref, {b0: np.float64(slow[0]), b1: np.float64(slow[1])}),
        with_gains(ref, {b0: tuned[b0], b1: tuned[b1]}),
        with_gains(base, {**tuned, b0: paper[b0], b1: paper[b1]}),
    ]
    need = int(np.ceil(float(s.latency) * 1000.0 - 1e-9)) + 1  # frames in flight at 1 kHz
    batch = stack([v.replace(frame_buffer=max(base.frame_buffer, need)) for v in variants])
    t0 = time.perf_counter()
    r = simulate_runs(lambda idx: batch, np.zeros(len(variants), np.int64),
                      save_every=base.n_steps // base.substeps, noise_seed=noise_seed)
    m = {k: np.asarray(getattr(r.metrics, k)) for k in ("status", "t_fail", "ise", "max_err",
                                                       "max_tau")}
    return [{"run": name, "status": describe_status(int(m["status"][i])),
             "t_fail": _num(m["t_fail"][i]), "ise": _num(m["ise"][i]),
             "max_err": _num(m["max_err"][i]), "max_tau": _num(m["max_tau"][i])}
            for i, name in enumerate(DIAGNOSES)], {"run_s": time.perf_counter() - t0}


def forms_cost(tables, single="tuned", joint="tuned_all_forms") -> dict:
    """What tuning over several update forms at once costs: per form of ``tables``
    (``{form: {gain set: heldout_table}}``) the held-out objective of the ``joint`` gains
    minus that of the gains tuned under one form (``single``), and their mean."""
    per = {f: t[joint]["objective"] - t[single]["objective"] for f, t in tables.items()
           if joint in t and single in t}
    return {"objective_difference": per,
            "mean_objective_difference": float(np.mean(list(per.values()))) if per else None,
            "note": f"held-out objective of the gains tuned over every form at once ({joint}) "
                    f"minus that of the gains tuned under one form ({single}), per form of "
                    f"the evaluation (positive: the joint gains are worse there)"}


def table_lines(table, *, title) -> list:
    """The printed table of :func:`heldout_table` rows ``{gain set: row}``."""
    lines = [title, f"{'gains':>17} {'objective':>10} {'med ISE':>10} {'med maxe':>9} "
                    f"{'failed':>7} {'nominal':>32}"]
    for name, row in table.items():
        ise = row["ise"]["median"] if row["ise"] else float("nan")
        me = row["max_err"]["median"] if row["max_err"] else float("nan")
        nom = row["nominal"]
        nom_txt = nom["status"] + (f" at {nom['t_fail']:.2f} s" if nom["t_fail"] else "")
        lines.append(f"{name:>17} {row['objective']:10.4g} {ise:10.4g} {me:9.3g} "
                     f"{row['n_failed']:3d}/{row['n_heldout']:<3d} {nom_txt:>32}")
    return lines


def diagnosis_lines(rows, *, title) -> list:
    """The printed lines of :func:`diagnose` rows."""
    fmt = lambda v, f: "n/a" if v is None else format(v, f)  # noqa: E731
    return [title] + [f"  {d['run']:54s} {d['status'][:32]:32s} "
                      + (f"t_fail {d['t_fail']:.2f} s" if d["t_fail"] is not None else
                         f"ISE {fmt(d['ise'], '.4g')}, max_err {fmt(d['max_err'], '.3g')}")
                      for d in rows]


def _gain_sets(paper, tuned, slow):
    """``{"paper", "tuned"[, "paper_slow_filter"]}`` (gain sets, NumPy float64)."""
    sets = {"paper": paper, "tuned": tuned}
    if slow is not None:  # what slowing the filter alone does
        sets["paper_slow_filter"] = {**paper, "gains.b0": np.float64(slow[0]),
                                     "gains.b1": np.float64(slow[1])}
    return sets


@dataclasses.dataclass
class RealisticTuning:
    """The whole of ``sweeps/tune_realistic.py`` (module docstring): tune, evaluate under
    each update form, diagnose, write.

    ``base``: the realistic scenario the gains are tuned under (its update form included);
    ``parametrization``: the tuned gains; ``objectives``: one :class:`~jaxvs.tuning.Objective`
    per stage (with the training noise seed); ``seed``/``heldout_seed``: the training and
    held-out plants (``batch``, ``heldout`` of them, ±``spread`` %;
    :func:`jaxvs.tuning.plant_batch`), the held-out noise from ``heldout_seed + 1``;
    ``eval_duration`` (s); ``slow_filter``: ``(b0, b1)`` of the paper's gains with a slowed
    filter, also evaluated (``None``: not); ``tune_forms``: also tune over these update forms
    at once (``None``: not); ``eval_forms``: the forms of the evaluation (the same plants
    under each); ``diagnose_forms``: the forms of the diagnosis (``None``: none); ``task``:
    the name of the task's preset function (for the texts). Every scenario is built and
    validated on construction, before anything compiles."""

    base: Scenario
    parametrization: GainParametrization
    objectives: list
    seed: int = 0
    heldout_seed: int = 1000
    batch: int = 4
    heldout: int = 16
    spread: float = 20.0
    eval_duration: float = 20.0
    slow_filter: tuple | None = (2500.0, 100.0)
    tune_forms: tuple | None = None
    eval_forms: tuple = ("rk4", "rk4_held", "euler")
    diagnose_forms: tuple | None = None
    task: str = "paper_scenario"

    def __post_init__(self):
        from ..sim.validation import validate
        from ..studies.monte_carlo import plant_batch

        self.form = self.base.control_update
        self.evalb = self.base.replace(duration=float(self.eval_duration))
        self.train = plant_batch(self.base, self.seed, self.batch, self.spread)
        self.held = plant_batch(self.evalb, self.heldout_seed, self.heldout, self.spread)
        validate(self.train)
        validate(self.held)
        self.joint = None if not self.tune_forms else with_forms(self.train, self.tune_forms)
        self.held_by_form = dict(zip(self.eval_forms, with_forms(self.held, self.eval_forms)))
        self.eval_by_form = dict(zip(self.eval_forms, with_forms(self.evalb, self.eval_forms)))
        self.diag_bases = dict(zip(self.diagnose_forms or (),
                                   with_forms(self.evalb, self.diagnose_forms or ())))
        self.base_text = ("realistic_scenario(" if self.task == "paper_scenario"
                          else f"{self.task}() on the hardware of realistic_scenario(")
        self.base_text += ")" if self.form == "rk4" else f"control_update={self.form!r})"
        self.result = self.joint_result = None
        self.stages, self.joint_stages, self.rows, self.joint_rows = [], [], [], []
        self.tables, self.diagnosis, self.timings = {}, {}, {}

    def header(self, iters) -> str:
        """The line printed before tuning (``iters`` per stage)."""
        pz = self.parametrization
        also = (f"; also over the update forms {', '.join(self.tune_forms)} at once"
                if self.tune_forms else "")
        return (f"tuning {pz.size} scalars ({','.join(pz.names)}) on {self.batch} plants "
                f"(±{self.spread:g} %, seed {self.seed}) under {self.base_text}, stages "
                f"{[o.horizon for o in self.objectives]} s x "
                f"{iters} iterations{also}")

    def tune(self, **kw):
        """:func:`tune_staged` on the training plants under the base's form (and, with
        ``tune_forms``, over those forms at once); ``kw``: its options."""
        t0 = time.perf_counter()
        self.result, self.stages, self.rows = tune_staged(self.train, self.parametrization,
                                                          self.objectives, **kw)
        if self.joint is not None:
            self.joint_result, self.joint_stages, self.joint_rows = tune_staged(
                self.joint, self.parametrization, self.objectives, **kw)
        self.timings["tune_s"] = time.perf_counter() - t0
        pz = self.parametrization
        self.paper = recorded_gains(self.base, pz.names)
        as64 = lambda p: pz.gain_set(p, self.base)  # noqa: E731
        self.tuned = as64(self.result.params)
        self.sets = _gain_sets(self.paper, self.tuned, self.slow_filter)
        if self.joint_result is not None:
            self.sets["tuned_all_forms"] = as64(self.joint_result.params)

    def evaluate(self, save_every=10):
        """Every gain set on the nominal and held-out plants under each evaluation form
        (:func:`evaluate_sets`, :func:`heldout_table`); the base's form also gives the
        nominal trajectories of the figure."""
        t0 = time.perf_counter()
        obj = dataclasses.replace(self.objectives[-1], horizon=float(self.eval_duration))
        self.rollouts = {}
        forms = dict(self.eval_by_form)
        if self.form not in forms:  # the tuned form is always evaluated
            forms[self.form] = self.evalb
            self.held_by_form[self.form] = self.held
        for form, nominal in forms.items():
            r = evaluate_sets(nominal, self.held_by_form[form], self.sets,
                              save_every=save_every, noise_seed=self.heldout_seed + 1)
            self.tables[form] = {
                name: heldout_table(obj, r[name].metrics)
                | {"gains": _diagonals(g, self.parametrization.names)}
                for name, g in self.sets.items()}
            if form == self.form:
                self.rollouts = r
        self.timings["eval_s"] = time.perf_counter() - t0

    def diagnose(self):
        """:func:`diagnose` under each diagnosis form."""
        t0 = time.perf_counter()
        for form, b in self.diag_bases.items():
            self.diagnosis[form], _ = diagnose(b, self.paper, self.tuned, self.heldout_seed + 1)
        if self.diag_bases:
            self.timings["diagnosis"] = {"wall_s": time.perf_counter() - t0}

    def write(self, out, *, config, title, info=None) -> dict:
        """``summary.json``, ``tuned_gains.json`` (``{gain: value}``), ``loss_history.csv``,
        ``tune_realistic_before_after.png`` and ``tune_realistic_loss.png`` into the folder
        ``out``; returns the summary."""
        from pathlib import Path

        from .._io import savefig, write_json, write_text
        from ..plots import tuning as tuning_plots
        from .report import HISTORY_FIELDS, gains_json

        out = Path(out)
        head = f"stage,horizon_s,iter,{HISTORY_FIELDS}"
        write_text(out / "loss_history.csv", "\n".join([head, *self.rows]) + "\n")
        files = ["summary.json", "tuned_gains.json", "loss_history.csv",
                 "tune_realistic_before_after.png", "tune_realistic_loss.png"]
        if self.joint_result is not None:
            write_text(out / "loss_history_all_forms.csv",
                       "\n".join([head, *self.joint_rows]) + "\n")
            write_json(out / "tuned_gains_all_forms.json",
                       gains_json(self.sets["tuned_all_forms"], self.parametrization.names))
            files += ["loss_history_all_forms.csv", "tuned_gains_all_forms.json"]
        table = self.tables[self.form]
        slow = self.slow_filter
        labels = {"paper": "paper gains", "tuned": "tuned gains",
                  "paper_slow_filter": (f"paper gains, filter b0 {slow[0]:g}, b1 {slow[1]:g}"
                                        if slow else ""),
                  "tuned_all_forms": "gains tuned over every form"}
        nominal_runs = {labels[name]: {
            "t": np.asarray(r.t)[0], "xi_err": np.asarray(r.xi_err)[0],
            "tau": np.asarray(r.tau)[0], "status": table[name]["nominal"]["status"],
            "t_fail": table[name]["nominal"]["t_fail"]} for name, r in self.rollouts.items()}
        savefig(tuning_plots.nominal_runs_figure(nominal_runs,
                                                 np.asarray(self.base.actuator.tau_max), title),
                out / "tune_realistic_before_after.png", dpi=120)
        savefig(tuning_plots.stages_loss_figure(self.stages), out / "tune_realistic_loss.png",
                dpi=120)
        write_json(out / "tuned_gains.json", gains_json(self.tuned, self.parametrization.names))
        pz, obj = self.parametrization, self.objectives[-1]
        summary = {
            "study": "tune_realistic",
            "config": {k: (str(v) if isinstance(v, Path) else v) for k, v in config.items()},
            "scenario": f"jaxvs.{self.base_text}", "tuned": list(pz.names),
            "tuned_scalars": pz.size,
            "bounds": {s.name: [s.lower, s.upper] for s in pz.specs},
            "objective": {"w_ise": obj.w_ise, "w_effort": obj.w_effort, "w_zone": obj.w_zone,
                          "diverged_loss": obj.diverged_loss,
                          "training_noise_seed": obj.noise_seed},
            "control_update": self.form,
            "evaluation": {"duration_s": self.eval_duration, "heldout_seed": self.heldout_seed,
                           "heldout_noise_seed": self.heldout_seed + 1,
                           "n_heldout": self.heldout,
                           "objective_note": "the tuning objective's weights over the "
                                             "evaluation duration on the held-out plants, "
                                             "failed runs masked with the penalty",
                           "statistics_over": "held-out runs that did not fail",
                           "control_updates": list(self.tables),
                           "common_random_numbers": "the same plants and pixel noise under "
                                                    "every update form"},
            "table": table, "table_by_form": self.tables,
            "diagnosis": self.diagnosis.get(self.form) if self.diagnosis else None,
            "diagnosis_by_form": self.diagnosis or None,
            "diagnosis_note": ("nominal plant, eval duration, the held-out noise key; each row "
                               "switches one effect of realistic_scenario() off (or swaps the "
                               "velocity filter b0, b1) with the paper's gains unless stated"),
            "stages": self.stages,
            "tune_all_forms": None if self.joint_result is None else {
                "control_updates": list(self.tune_forms), "stages": self.joint_stages,
                "objective": "the mean over the forms of each form's batch objective (the "
                             "same training plants and noise under every form)",
                "cost": forms_cost(self.tables)},
            "files": files,
            "run_info": (info or {}) | {"eval_s": self.timings.get("eval_s"),
                                        "diagnosis": self.timings.get("diagnosis")},
        }
        write_json(out / "summary.json", summary)
        self.summary = summary
        return summary

    def lines(self) -> list:
        """The printed report: the held-out tables per form, the cost of tuning over every
        form, the diagnosis per form and the tuned gains."""
        out = []
        for form, table in self.tables.items():
            what = "" if list(self.tables) == [self.form] else f", control_update {form}"
            out += table_lines(table, title=f"\nheld-out plants (seed {self.heldout_seed}, "
                                            f"n = {self.heldout}) and the nominal plant, "
                                            f"{self.eval_duration:g} s{what}:")
        if self.joint_result is not None:
            cost = forms_cost(self.tables)
            out.append("\ncost of tuning over the forms " + ", ".join(self.tune_forms)
                       + " at once (held-out objective, tuned_all_forms - tuned): "
                       + ", ".join(f"{f} {v:+.4g}" for f, v in
                                   cost["objective_difference"].items()))
        for form, rows in self.diagnosis.items():
            what = "" if list(self.diagnosis) == [self.form] == ["rk4"] else f", {form} update"
            out += diagnosis_lines(rows, title=f"\ndiagnosis (nominal plant, paper gains "
                                               f"unless stated{what}):")
        out.append(f"tuned gains: {self.tables[self.form]['tuned']['gains']}")
        return out


def _diagonals(gains, names):
    from .report import diagonals

    return diagonals(gains, names)
