"""Why a run of a study failed: the step check and the failure classes.

A fixed RK4 step can be too coarse for stiff runs (large ``Lambda`` or ``K``, or a large
start-up error, make the adaptation and joint loops fast): :func:`step_check` re-runs chosen
runs of a study with the step ``dt / F`` (same samples, same gains). :func:`check_failures`
re-runs every failed run that way and gives each failed run one class, the first that
applies:

* ``started_in_zone``: the run starts inside the obstacle's r-zone, ``|p(q0) - c| - rho < r``
  from its own scenario (:func:`jaxvs.model.workspace.start_clearance`): another task.
* ``unreachable``: the object path, moved out of the r-zone as the impedance filter moves the
  end effector, leaves the arm's reach (:func:`jaxvs.model.workspace.reach_margin` ``< 0``).
* ``not_checked``: no step check was made (``factor = 0``).
* ``step_limited``: fails at ``dt``, runs at ``dt / F``: the integrator's limit.
* ``controller_divergence``: still fails at ``dt / F``: the controller's limit. This is the
  headline divergence figure of a study.

Runs that did not fail are ``"ok"``.
"""

from __future__ import annotations

import dataclasses

import numpy as np

from .._checks import is_integer
from ..errors import StudyError
from ..model.workspace import reach_margin, start_clearance, started_in_zone
from .engine import run_study

OK = "ok"
FAILURE_CLASSES = ("controller_divergence", "step_limited", "started_in_zone", "unreachable",
                   "not_checked")
NOT_RUN = -1  # fine_status of a run that was not re-run


def step_check(study, runs, *, factor=4, chunk=256, progress=False, executor=None):
    """Re-run runs ``runs`` of a study (a :class:`~jaxvs.studies.MonteCarlo` or
    :class:`~jaxvs.studies.GainGrid`: anything with ``base``, ``seed`` and ``build``) with
    the step ``dt / factor``, pixel noise keyed by the run's index in the study as there
    (noise seed ``seed + 1``: a camera frame gets the study's noise; a continuous loop draws
    per step, so ``dt / F`` draws other samples). A study over every device and process:
    every process must call it; ``executor``: its chunks as tasks of an executor, as for
    :func:`~jaxvs.studies.run_study`. Returns their metrics ``{name: (len(runs),)}``
    (``None`` for no runs)."""
    _check_factor(factor)
    runs = np.asarray(runs, np.int64).reshape(-1)
    if runs.size == 0:
        return None
    fine = dataclasses.replace(study, base=study.base.replace(dt=study.base.dt / factor))
    res = run_study(lambda idx: fine.build(runs[np.asarray(idx)]), runs.size, chunk=chunk,
                    config={"step_check": factor}, noise_seed=study.seed + 1,
                    noise_index=runs, noisy=getattr(study, "noisy", None), progress=progress,
                    desc=f"step check dt/{factor}", executor=executor)
    return res.metrics


def _check_factor(factor, allow_zero=False):
    if not is_integer(factor) or not (
            factor >= 2 or (allow_zero and factor == 0)):
        raise StudyError(f"factor must be an integer >= 2{' or 0' if allow_zero else ''}, "
                         f"got {factor!r}")


def classify(status, in_zone, reach, fine_status):
    """The class of every run (str (n,)) from its status at ``dt``, whether it started in the
    zone, its reach margin (m) and its status at ``dt / F`` (:data:`NOT_RUN` if not re-run);
    rules in the module docstring."""
    status = np.asarray(status)
    fine_status = np.asarray(fine_status)
    out = np.full(status.shape, OK, dtype=object)
    failed = status != 0
    rules = (("started_in_zone", np.asarray(in_zone, bool)),
             ("unreachable", np.asarray(reach) < 0),
             ("not_checked", fine_status == NOT_RUN),
             ("step_limited", fine_status == 0),
             ("controller_divergence", np.ones(status.shape, bool)))
    todo = failed.copy()
    for name, hit in rules:
        sel = todo & hit
        out[sel] = name
        todo &= ~sel
    return out.astype(str)


@dataclasses.dataclass
class Failures:
    """The failure classes of a study's runs (:func:`check_failures`).

    ``classes`` str (n,): ``"ok"`` or one of :data:`FAILURE_CLASSES`; ``start_clearance``
    (n,) m and ``started_in_zone`` (n,) bool for every run; ``reach_margin`` (n,) m for the
    failed runs (NaN elsewhere); ``factor`` the step-check factor (0: none); ``checked`` the
    re-run runs and ``fine`` their metrics at ``dt / factor`` (``None`` when none).
    """

    classes: np.ndarray
    start_clearance: np.ndarray
    started_in_zone: np.ndarray
    reach_margin: np.ndarray
    factor: int
    checked: np.ndarray
    fine: dict | None

    def counts(self) -> dict:
        """``{class: number of runs}`` for every class of :data:`FAILURE_CLASSES`."""
        return {c: int(np.sum(self.classes == c)) for c in FAILURE_CLASSES}

    def fine_status(self):
        """Status at ``dt / factor`` of every run (:data:`NOT_RUN` where not re-run)."""
        out = np.full(self.classes.shape, NOT_RUN, np.int64)
        if self.fine is not None:
            out[self.checked] = self.fine["status"]
        return out


def check_failures(study, result, *, factor=4, chunk=256, progress=False, block=4096,
                   executor=None):
    """Classify every run of a finished study (module docstring).

    Args:
      study: the :class:`~jaxvs.studies.MonteCarlo` or :class:`~jaxvs.studies.GainGrid`.
      result: its complete :class:`~jaxvs.studies.StudyResult`.
      factor: re-run the failed runs at ``dt / factor`` (0: no step check, failed runs are
        ``not_checked`` unless they started in the zone or are unreachable).
      chunk: runs per chunk of the step check.
      progress: progress bar of the step check.
      block: runs built at a time to compute the start clearances.
      executor: the step check's chunks as tasks of an executor (:func:`step_check`).

    Returns:
      A :class:`Failures`.
    """
    if result.metrics is None:
        raise StudyError("check_failures needs a complete study result")
    _check_factor(factor, allow_zero=True)
    status = np.asarray(result.metrics["status"])
    n = status.size
    clearance, in_zone = np.empty(n), np.empty(n, bool)
    for s in range(0, n, block):
        batch = study.build(np.arange(s, min(s + block, n)))
        clearance[s:s + block] = start_clearance(batch)
        in_zone[s:s + block] = started_in_zone(batch)
    failed = np.flatnonzero(status != 0)
    reach = np.full(n, np.nan)
    if failed.size:
        reach[failed] = reach_margin(study.build(failed))
    fine = step_check(study, failed, factor=factor, chunk=chunk, progress=progress,
                      executor=executor) if factor else None
    fine_status = np.full(n, NOT_RUN, np.int64)
    if fine is not None:
        fine_status[failed] = fine["status"]
    classes = classify(status, in_zone, np.where(np.isnan(reach), np.inf, reach), fine_status)
    return Failures(classes=classes, start_clearance=clearance, started_in_zone=in_zone,
                    reach_margin=reach, factor=int(factor),
                    checked=failed if factor else failed[:0], fine=fine)


def check_grid(grid, table, best, failures, *, metric="ise", chunk=256, progress=False,
               executor=None):
    """The step check of a grid (:class:`~jaxvs.studies.GainGrid` with its
    :func:`~jaxvs.studies.grid_table` ``table``, :func:`~jaxvs.studies.best_point` ``best``
    and :func:`check_failures` ``failures``): the points with a failed run, how many of them
    have no run that fails at ``dt / factor`` (integrator-limited), and the best point's runs
    re-run at ``dt / factor`` (:func:`step_check`: a study, every process takes part) with
    their mean ``metric`` (``executor``: as for :func:`step_check`). Returns a dict for
    ``summary.json``."""
    diverged = np.flatnonzero(table["frac_diverged"] > 0)
    classes = failures.classes.reshape(grid.n_points, grid.runs_per_point)
    limited = [p for p in diverged
               if np.all((classes[p] == "ok") | (classes[p] == "step_limited"))]
    out = {"factor": failures.factor, "dt_fine": grid.base.dt / failures.factor,
           "diverged_points": int(diverged.size),
           "diverged_points_ok_at_fine_step": len(limited)}
    if best is not None:
        runs = best["point"] * grid.runs_per_point + np.arange(grid.runs_per_point)
        m = step_check(grid, runs, factor=failures.factor, chunk=chunk, progress=progress,
                       executor=executor)
        v = np.asarray(m[metric], np.float64)
        v = v[np.isfinite(v)]
        out["best_metric_dt"] = float(best[f"mean_{metric}"])
        out["best_metric_fine"] = float(np.mean(v)) if v.size else None
        out["best_diverged_at_fine_step"] = bool(np.any(np.asarray(m["status"]) != 0))
    return out
