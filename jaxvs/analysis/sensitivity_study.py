"""The sensitivity study of ``sweeps/sensitivity.py``: which uncertainty matters, on the
paper's ideal loop and on the realistic hardware, by global Sobol' indices, exact local
gradients and the quantities that separate failed from healthy runs
(:mod:`jaxvs.analysis.sensitivity`).

Presets (:data:`PRESETS`): ``"paper"`` is a task of the continuous loop (default
:func:`jaxvs.paper_scenario`, docs/model.md §2–§8) under
:func:`jaxvs.studies.default_model`; ``"realistic"`` is the same task on the realistic
hardware (docs/model.md §11: 1 kHz digital control, 50 Hz camera, 20 ms latency, 0.5 px
noise, quantisation, field of view, torque limits, friction; for the paper's task this is
:func:`jaxvs.realistic_scenario`) with the velocity filter retuned to the camera, under the
default model plus joint friction ±:data:`FRICTION_PERCENT` % (the sensor timing stays
fixed: latency and frame period must remain multiples of the control period), optionally
with another update form of the digital controller (``control_update``, §11).
"""

from __future__ import annotations

import dataclasses
import time
from pathlib import Path

import numpy as np

PRESETS = ("paper", "realistic")
FRICTION_PERCENT = 50.0
REPORTED = ("ise", "log_ise", "max_err", "failed")  # the metrics report_lines names


def preset(name, *, task=None, duration=8.0, dt=1e-3, dtype="float32", spread=1.0,
           filter=(2500.0, 100.0), control_update=None):
    """``(base scenario, uncertainty model, description)`` of preset ``name``
    (:data:`PRESETS`, module docstring). ``task``: a function of the continuous loop's
    presets (default :func:`jaxvs.paper_scenario`) taking ``duration``, ``dt``, ``dtype``;
    ``filter``: ``(b0 1/s², b1 1/s)`` of the realistic preset's velocity filter;
    ``control_update``: the realistic preset's update form (static, docs/model.md §11;
    ``None``: the preset's, ``"rk4"``). A :class:`~jaxvs.ScenarioError` names the options
    (``--duration/--dt (NAME preset): ...``). A planar arm's task (``three_link``,
    docs/model.md §14) takes the paper preset with :func:`jaxvs.studies.default_model`'s arm
    form (:func:`jaxvs.studies.arm_default_model`); its realistic preset is refused
    (:class:`~jaxvs.StudyError`): the realistic hardware is the paper's two joints'."""
    from ..errors import ScenarioError, StudyError
    from ..sim.scenario import paper_scenario
    from ..presets import (check_paper_arm, control_update as set_update, hardware_scenario,
                           with_hardware)
    from ..sim.scenario import is_arm
    from ..studies import default_model
    from ..studies.uncertainty import UncertaintyModel, Uniform

    if name not in PRESETS:
        raise StudyError(f"preset must be one of {PRESETS}, got {name!r}")
    task = task or paper_scenario
    common = dict(duration=duration, dt=dt, dtype=dtype)
    try:  # the options' scenario of each preset, validated (named by the options)
        sc = task(**common)
    except ScenarioError as exc:
        raise ScenarioError(f"--duration/--dt ({name} preset): {exc}") from exc
    if name == "realistic":
        try:
            check_paper_arm(sc, "the realistic preset's hardware")
        except ScenarioError as exc:
            raise StudyError(f"{exc}; give the paper preset alone") from exc
        try:
            with_hardware(sc)
        except ScenarioError as exc:
            raise ScenarioError(f"--duration/--dt ({name} preset): {exc}") from exc
    model = default_model(spread, base=sc)
    what = "" if task is paper_scenario else f" ({task.__name__}'s task)"
    if name == "paper":
        which = ("arm_default_model(base)" if is_arm(sc.plant)
                 else "default_model()")
        return sc, model, f"jaxvs.{task.__name__}() under jaxvs.studies.{which}"
    b0, b1 = filter
    base = hardware_scenario(task, **common, gains=sc.gains.replace(b0=np.float64(b0),
                                                                    b1=np.float64(b1)))
    if control_update is not None:
        base = set_update(base, control_update, f"--control-update {control_update}")
    s = FRICTION_PERCENT * spread
    model = UncertaintyModel({**model.dists,
                              "plant.friction_viscous": Uniform(s),
                              "plant.friction_coulomb": Uniform(s)},
                             start_margin=model.start_margin)
    form = "" if control_update is None else f", control_update={control_update}"
    text = (f"jaxvs.realistic_scenario(){what} with b0={b0:g}, b1={b1:g}{form}, under the "
            f"default model plus joint friction (viscous and Coulomb) +-{s:g} %")
    return base, model, text


def with_design(model, design, n):
    """``model`` with the sampling ``design`` (``"random"``: keyed draws, ``"lhs"``,
    ``"sobol"``) of ``n`` points (:class:`~jaxvs.studies.uncertainty.UncertaintyModel`)."""
    return (model if design == "random"
            else dataclasses.replace(model, design=design, n_design=int(n)))


def analyse(base, model, runs, *, seed=0, chunk=128, jac_chunk=64, condition_starts=True,
            confidence=0.95, n_resamples=999, design="sobol", progress=True):
    """Both analyses of one preset: the Sobol' study of ``runs`` base samples
    (:func:`~jaxvs.analysis.sensitivity.sobol_study`, ``runs (d + 2)`` runs), the local
    sensitivities of a ``runs``-run sample of ``design``
    (:func:`~jaxvs.analysis.sensitivity.local_sensitivities`), their rank agreement and the
    failure drivers of both samples (the start clearance, m, as a derived quantity).
    Returns ``(block, sobol study, local sensitivities, arrays)``: the summary block, the
    result objects and the arrays of ``samples_<preset>.npz``."""
    from ..model.workspace import start_clearance
    from ..studies import MonteCarlo
    from . import sensitivity as sens

    t0 = time.perf_counter()
    sob = sens.sobol_study(base, model, runs, seed=seed, chunk=chunk,
                           condition_starts=condition_starts, confidence=confidence,
                           n_resamples=n_resamples, progress=progress)
    t1 = time.perf_counter()
    mc_model = with_design(model, design, runs)
    loc = sens.local_sensitivities(base, mc_model, runs, seed=seed, chunk=jac_chunk,
                                   progress=progress)
    t2 = time.perf_counter()
    labels = sob.indices.inputs + ["start_clearance (derived, m)"]
    x_ab, clr_ab, met = sob.samples
    clr_mc = start_clearance(MonteCarlo(base, mc_model, seed).build(np.arange(runs)))
    starts = "starts kept outside the zone" if sob.conditioned else "starts as drawn"
    drivers = {
        "sobol_A_B": {"sample": f"the {x_ab.shape[0]} independent points of the Sobol' A and "
                                f"B matrices ({starts})",
                      **sens.failure_drivers(np.column_stack([x_ab, clr_ab]),
                                             np.asarray(met["status"]) != 0, labels)},
        "monte_carlo": {"sample": f"the {runs}-run gradient sample ({design} design, "
                                  f"starts outside the zone)",
                        **sens.failure_drivers(np.column_stack([loc.x, clr_mc]), ~loc.healthy,
                                               labels)},
    }
    idx = sob.indices
    block_sobol = {
        "estimator": "scipy.stats.sobol_indices (Saltelli 2010), BCa bootstrap "
                     "(SobolResult.bootstrap)",
        "n": idx.n, "dimensions": len(labels), "evaluations": idx.n_evaluations,
        "confidence": idx.confidence, "n_resamples": idx.n_resamples,
        "starts_conditioned": sob.conditioned,
        "calls": sob.calls, "healthy_range_of_A": sob.bounds,
        "healthy_values_outside": sob.outside, "censored_healthy_values": sob.censored,
        "dropped_metrics": sob.dropped, "noise_share": sob.noise_share,
        "indices": idx.table(),
        "top_total": {m: [{"quantity": q, **idx.table()[m][q]} for q in idx.ranking(m)[:5]]
                      for m in idx.outputs},
    }
    block_grad = {"design": design, "runs": runs,
                  "healthy_runs": int(loc.healthy.sum()),
                  "importance": "mean over healthy runs of |d metric / d x| * std(x), "
                                "metric units",
                  "metrics": {**loc.ranking(),
                              **{k: v for k, v in loc.ranking(log=True).items()
                                 if k in sens.LOG_METRICS}}}
    agree = sens.compare_rankings(idx, loc)
    t3 = time.perf_counter()
    timings = {"sobol_s": t1 - t0, "gradient_s": t2 - t1, "post_s": t3 - t2,
               "sobol_runs": idx.n_evaluations + (idx.n if sob.noise_share is not None else 0),
               "gradient_runs": runs}
    arrays = dict(quantities=np.array(sob.indices.inputs), sobol_x=x_ab,
                  sobol_start_clearance=clr_ab, **{f"sobol_{k}": v for k, v in met.items()},
                  grad_metrics=np.array(loc.metrics), grad_x=loc.x, grad_values=loc.values,
                  grad_jac=loc.jac, grad_status=loc.status, grad_start_clearance=clr_mc)
    return dict(sobol=block_sobol, gradient_ranking=block_grad, rank_agreement=agree,
                failure_drivers=drivers, timings=timings), sob, loc, arrays


def write_preset(out, name, block, sob, loc, arrays, *, plots=True) -> list:
    """``samples_<name>.npz`` and, with ``plots``, ``sensitivity_<name>.png`` (Sobol'
    indices) and ``gradient_<name>.png`` (gradient ranking) in the folder ``out``; returns
    the file names."""
    from .._io import savefig, write_npz
    from ..plots import sensitivity as sens_plots

    out = Path(out)
    write_npz(out / f"samples_{name}.npz", **arrays)
    files = [f"samples_{name}.npz"]
    if plots:
        f1, f2 = f"sensitivity_{name}.png", f"gradient_{name}.png"
        savefig(sens_plots.sobol_figure(sob.indices, name), out / f1, dpi=110)
        savefig(sens_plots.gradient_figure(loc, sob.indices, name), out / f2, dpi=110)
        files += [f1, f2]
    return files


def write_summary(out, blocks, *, config, seed, files, info=None):
    """``summary.json`` of the study in the folder ``out``: ``blocks`` ``{preset: {"setup",
    "sobol", "gradient_ranking", "rank_agreement", "failure_drivers", "timings"}}``
    (:func:`analyse`'s blocks with the preset's description), ``config``, ``seed``, the
    files written, ``info`` as ``run_info``."""
    from .._version import __version__
    from .._io import write_json

    write_json(Path(out) / "summary.json", {
        "study": "sensitivity", "version": __version__, "seed": seed,
        "config": config,
        "sobol": {k: v["sobol"] for k, v in blocks.items()},
        "gradient_ranking": {k: v["gradient_ranking"] for k, v in blocks.items()},
        "rank_agreement": {k: v["rank_agreement"] for k, v in blocks.items()},
        "failure_drivers": {k: v["failure_drivers"] for k, v in blocks.items()},
        "setup": {k: v["setup"] for k, v in blocks.items()},
        "files": files, "run_info": info})


def report_lines(name, block) -> list:
    """The printed lines of one preset: Sobol' runs and failures, healthy gradient runs, the
    top three total indices of :data:`REPORTED` metrics with their intervals and the rank
    agreement."""
    s = block["sobol"]
    fails = ", ".join(f"{c['call']} {c['failed']}/{c['runs']}" for c in s["calls"])
    lines = [f"[{name}] {s['evaluations']} Sobol' runs (failed: {fails}); "
             f"{block['gradient_ranking']['healthy_runs']}/{block['gradient_ranking']['runs']} "
             f"healthy gradient runs"]
    for m in REPORTED:
        if m in s["top_total"]:
            top = ", ".join(f"{r['quantity']} {r['ST']:.2f} {_ci(r['ST_ci'])}"
                            for r in s["top_total"][m][:3])
            rho = block["rank_agreement"].get(m, {}).get("rho")
            lines.append(f"  {m}: ST {top}" + (f"; Spearman(ST, gradient) {rho:.2f}"
                                               if rho is not None else ""))
    return lines


def _ci(ci):
    return "[no interval]" if ci is None else f"[{ci[0]:.2f}, {ci[1]:.2f}]"
