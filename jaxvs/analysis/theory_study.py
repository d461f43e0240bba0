"""Section 5 of the paper checked over a Monte Carlo sample of plants and a sweep of gains
(``sweeps/theory_check.py``), with the statistics of the check.

For every sweep point (one at a time around the paper's gains: ``K``, ``Lambda``, and the
velocity filter's bandwidth ``w`` with a double pole at ``-w``, ``b0 = w²``, ``b1 = 2w``,
docs/model.md §4, §6) the same sample of true plants is simulated as one ``jax.vmap`` batch
of :func:`jaxvs.simulate` (float64, RK4) and analysed with :mod:`jaxvs.analysis.theory`
(docs/model.md §9, §13): late-time ``V`` and ``|e|`` against the predicted bounds of
eq. (30), envelope violations, ``eps`` against the paper's ``eps_paper``, and how each moves
with the gains, the filter and the inertia (Remark 2). :func:`identity_scaling` measures how
the eq. (21) residual along a saved run scales with ``dt``.

Statistics (:func:`stats`, :func:`orders`, :func:`spearman`, :func:`loglog_slope`) take
NumPy arrays and leave out what is not finite (failed runs, samples without a bound).
"""

from __future__ import annotations

import dataclasses
import typing
import time
from pathlib import Path

import numpy as np

if typing.TYPE_CHECKING:
    from ..sim.scenario import Scenario
    from ..studies.uncertainty import UncertaintyModel

DT = 1e-3                                       # s, RK4 step of every run
K_VALUES = (50.0, 100.0, 200.0, 400.0)          # N m s/rad, K = k I (paper: 100)
LAMBDA_VALUES = (7.5, 15.0, 30.0)               # 1/s, Lambda = l I (paper: 15)
W_VALUES = (50.0, 100.0, 200.0, 400.0)          # rad/s, double pole at -w (paper: 200)
NOMINAL = dict(K=100.0, Lambda=15.0, w=200.0)
N_ENVELOPE_RUNS = 3
SCALING_DTS = (2e-3, 1e-3, 5e-4)
SCALING_HORIZON = 3.5
# Runs per jit(vmap) call: batches are split into chunks of at most CHUNK runs (the same
# compiled program for all; memory bounded by the saved trajectories of one chunk).
CHUNK = 64
TREND_FIELDS = ("V_late", "V_nu_late", "envelope_late", "ultimate", "ultimate_restart",
                "e_late", "e_bound", "e_bound_restart", "eps_sup", "eps_late",
                "eps_gap_late", "gamma")


# --- statistics ---------------------------------------------------------------------------------

def stats(x) -> dict:
    """Count ``n``, median, min, max, 5th and 95th percentile of the finite values of ``x``
    (``n = 0`` and ``None`` values when there are none)."""
    x = np.asarray(x, np.float64)
    f = x[np.isfinite(x)]
    if f.size == 0:
        return dict(n=0, median=None, min=None, max=None)
    return dict(n=int(f.size), median=float(np.median(f)), min=float(f.min()),
                max=float(f.max()), p05=float(np.percentile(f, 5)),
                p95=float(np.percentile(f, 95)))


def orders(pred, meas):
    """``log10(predicted / measured)`` per run (n,): how many orders of magnitude a bound
    lies above the measured value (NaN where either is not a positive finite number)."""
    pred, meas = np.asarray(pred, np.float64), np.asarray(meas, np.float64)
    ok = np.isfinite(pred) & np.isfinite(meas) & (pred > 0) & (meas > 0)
    return np.where(ok, np.log10(np.where(ok, pred, 1.0) / np.where(ok, meas, 1.0)), np.nan)


def spearman(x, y):
    """Spearman's rank correlation of the pairs where both are finite (``None`` with fewer
    than 3 pairs). Ties take their order of appearance, not average ranks: it is meant for
    continuous values (the runs' inertia constants and bounds), where ties do not occur."""
    x, y = np.asarray(x, np.float64), np.asarray(y, np.float64)
    ok = np.isfinite(x) & np.isfinite(y)
    if ok.sum() < 3:
        return None
    rx, ry = (np.argsort(np.argsort(a[ok])).astype(float) for a in (x, y))
    c = np.corrcoef(rx, ry)[0, 1]
    return None if not np.isfinite(c) else float(c)


def loglog_slope(x, y):
    """Least-squares slope of ``log y`` against ``log x`` over the pairs where both are
    positive and finite (``None`` with fewer than 2 pairs or a single ``x``): the order of a
    power law ``y ~ x^p``."""
    x, y = np.asarray(x, np.float64), np.asarray(y, np.float64)
    ok = np.isfinite(x) & np.isfinite(y) & (x > 0) & (y > 0)
    if ok.sum() < 2 or np.ptp(np.log(x[ok])) == 0:
        return None
    return float(np.polyfit(np.log(x[ok]), np.log(y[ok]), 1)[0])


def point_report(s, failed) -> dict:
    """Statistics of one sweep point over its runs: ``s`` holds the per-run
    :class:`jaxvs.analysis.theory.Summary` fields ``{name: (n,)}``, ``failed`` (n,) bool the
    runs left out of the value statistics; the orders of the bounds over the measured
    values and the runs whose envelope was violated."""
    ok = ~failed
    rep = {k: stats(np.asarray(v)[ok]) for k, v in s.items()
           if k not in ("violated", "failed")}
    rep["orders_V_ultimate"] = stats(orders(s["ultimate"], s["V_late"])[ok])
    rep["orders_V_envelope"] = stats(orders(s["envelope_late"], s["V_late"])[ok])
    rep["orders_V_ultimate_restart"] = stats(orders(s["ultimate_restart"], s["V_late"])[ok])
    rep["orders_Vnu_envelope_restart"] = stats(
        orders(s["envelope_late_restart"], s["V_nu_late"])[ok])
    rep["orders_e"] = stats(orders(s["e_bound"], s["e_late"])[ok])
    rep["orders_e_restart"] = stats(orders(s["e_bound_restart"], s["e_late"])[ok])
    rep["runs_failed"] = int(failed.sum())
    rep["runs_violated"] = int(np.asarray(s["violated"])[ok].sum())
    rep["fraction_runs_violated"] = float(np.asarray(s["violated"])[ok].mean()) if ok.any() \
        else None
    rep["fraction_runs_violated_restart"] = (
        float((np.asarray(s["frac_violated_restart"])[ok] > 0).mean()) if ok.any() else None)
    rep["fraction_runs_eq30_violated"] = (
        float((np.asarray(s["frac_eq30_violated"])[ok] > 0).mean()) if ok.any() else None)
    return rep


def identity_scaling(make=None) -> dict:
    """Max ``|eq. (21) residual|`` with a finite-difference ``nu''`` along the saved run
    (every step) on ``t`` in ``[0.2, SCALING_HORIZON - 0.2]`` s, at the steps
    :data:`SCALING_DTS` (the nominal plant of ``make``, default
    :func:`jaxvs.paper_scenario`, float64; the paper's refractory force stays off before the
    first approach at ~4 s), the jvp residual, and the order of the fall (should be 4)."""
    from ..sim import rollout
    from ..sim.scenario import paper_scenario
    from . import theory

    make = make or paper_scenario
    out = []
    for dt in SCALING_DTS:
        sc = make(dtype="float64", dt=dt, duration=SCALING_HORIZON)
        tr = theory.analyze(rollout.simulate(sc, save_every=1), sc).trace
        t = np.asarray(tr.t)
        m = (t >= 0.2) & (t <= SCALING_HORIZON - 0.2)
        r_fd = np.linalg.norm(np.asarray(theory.identity_residual_fd(tr))[m], axis=-1).max()
        r_jvp = np.linalg.norm(np.asarray(tr.residual), axis=-1).max()
        out.append(dict(dt=dt, residual_fd_max=float(r_fd), residual_jvp_max=float(r_jvp)))
    for a, b in zip(out, out[1:]):
        b["ratio_to_previous"] = a["residual_fd_max"] / b["residual_fd_max"]
    return dict(window_s=[0.2, SCALING_HORIZON - 0.2], steps=out,
                order=loglog_slope([o["dt"] for o in out], [o["residual_fd_max"] for o in out]),
                note="eq. 21 residual with nu'' by 5-point central differences of nu' along "
                     "the saved trajectory (save_every=1): should fall like dt^4; with jvp "
                     "derivatives it is rounding")


# --- the sweep ----------------------------------------------------------------------------------

def sweep_points():
    """``[(label, axis, value, {K, Lambda, w})]``: the nominal point, then one axis at a
    time."""
    pts = [("nominal", "nominal", None, dict(NOMINAL))]
    for axis, values in (("K", K_VALUES), ("Lambda", LAMBDA_VALUES), ("w", W_VALUES)):
        for v in values:
            if v != NOMINAL[axis]:
                pts.append((f"{axis}={v:g}", axis, v, {**NOMINAL, axis: v}))
    return pts


def with_gains(batch, g):
    """The plant batch with the gains of sweep point ``g`` (every run): the law's ``K = k I``
    and ``Lambda = l I`` (``controller.K``, ``controller.Lambda``), the velocity filter's
    ``b0 = w²``, ``b1 = 2 w``."""
    n = np.shape(batch.q0)[0]
    full = lambda a: np.broadcast_to(np.asarray(a, np.float64), (n, *np.shape(a))).copy()  # noqa
    w = g["w"]
    law = batch.controller.replace(K=full(g["K"] * np.eye(2)),
                                   Lambda=full(g["Lambda"] * np.eye(2)))
    gains = batch.gains.replace(b0=full(w * w), b1=full(2.0 * w))
    return batch.replace(controller=law, gains=gains)


@dataclasses.dataclass
class TheorySweep:
    """The sweep of :func:`theory_sweep`: ``points`` ``[(label, axis, value, gains,
    {field: (n,)}, failed (n,))]``, ``betas`` (``beta_1``, ``lam_H`` of the nominal point's
    runs), ``curves`` (the first runs' ``V`` and envelopes, for the figure), ``scaling``
    (:func:`identity_scaling`), ``timings`` (s)."""

    base: Scenario
    plants: Scenario  # a batch of n runs
    model: UncertaintyModel
    seed: int
    save_every: int
    points: list
    betas: dict
    curves: dict
    scaling: dict
    timings: dict
    t_start: float = 0.0  # time.perf_counter() at the start (for timings["total_s"])

    def report(self) -> dict:
        """Per sweep point :func:`point_report` with the gains and the inertia rank
        correlations (Remark 2: against ``beta_1``)."""
        out = {}
        b = self.betas
        for label, axis, value, g, s, failed in self.points:
            rep = point_report(s, failed)
            rep["gains"] = g
            rep["inertia"] = {f: {"spearman_beta_1": spearman(b["beta_1"][~failed],
                                                              s[f][~failed]),
                                  "loglog_slope_beta_1": loglog_slope(b["beta_1"][~failed],
                                                                      s[f][~failed])}
                              for f in ("ultimate", "ultimate_restart", "V_late", "e_late",
                                        "eps_late", "e_bound_restart")}
            out[label] = rep
        return out

    def trends(self) -> dict:
        """Per axis (``K``, ``Lambda``, ``w``): the medians of :data:`TREND_FIELDS` over the
        runs that did not fail, against the axis value, and their log-log slope."""
        trends = {}
        for axis in ("K", "Lambda", "w"):
            pts = [(g[axis], s, f) for _, _, _, g, s, f in self.points
                   if all(g[k] == NOMINAL[k] for k in NOMINAL if k != axis)]
            pts.sort(key=lambda p: p[0])
            xs = [p[0] for p in pts]
            tr = {"values": xs}
            for f in TREND_FIELDS:
                med = [float(np.nanmedian(np.where(fl, np.nan, s[f]))) for _, s, fl in pts]
                tr[f] = dict(median=med, loglog_slope=loglog_slope(xs, med))
            trends[axis] = tr
        return trends

    def summary(self, report=None) -> dict:
        """``summary.json``'s content (without ``run_info``)."""
        from .._version import __version__
        from ..sim.scenario import scenario_to_dict
        from . import theory

        report = report or self.report()
        nom = report["nominal"]
        pts = self.points
        headline = {
            "V_late_median": nom["V_late"]["median"],
            "envelope_late_median": nom["envelope_late"]["median"],
            "ultimate_median": nom["ultimate"]["median"],
            "ultimate_restart_median": nom["ultimate_restart"]["median"],
            "orders_V_ultimate_median": nom["orders_V_ultimate"]["median"],
            "orders_V_ultimate_restart_median": nom["orders_V_ultimate_restart"]["median"],
            "orders_e_median": nom["orders_e"]["median"],
            "orders_e_restart_median": nom["orders_e_restart"]["median"],
            "runs_violated_total": int(sum(r["runs_violated"] for r in report.values())),
            "runs_failed_total": int(sum(r["runs_failed"] for r in report.values())),
            "max_time_fraction_violated": float(max(np.nanmax(s["frac_violated"])
                                                    for *_, s, _ in pts)),
            "max_time_fraction_eq30_violated": float(max(np.nanmax(s["frac_eq30_violated"])
                                                         for *_, s, _ in pts)),
            "eps_gap_late_median": nom["eps_gap_late"]["median"],
            "residual_rel_max": float(max(np.nanmax(s["residual_rel"]) for *_, s, _ in pts)),
            "dV_rel_max": float(max(np.nanmax(s["dV_rel"]) for *_, s, _ in pts)),
            "identity_dt_order": self.scaling["order"],
        }
        base = self.base
        return {
            "config": {"runs": int(np.shape(self.plants.q0)[0]), "seed": self.seed,
                       "duration": base.duration, "dt": base.dt,
                       "save_every": self.save_every, "dtype": base.dtype,
                       "integrator": base.integrator, "late_window": "last quarter of the run",
                       "chunk": CHUNK, "t_restart": float(base.transient),
                       "sweep": {"K": K_VALUES, "Lambda": LAMBDA_VALUES, "w": W_VALUES,
                                 "nominal": NOMINAL, "filter": "b0 = w^2, b1 = 2 w"},
                       "uncertainty": self.model.describe(),
                       "base_scenario": scenario_to_dict(base)},
            "seed": self.seed,
            "version": __version__,
            "delta_eta": "per run: minimise rho(T)/gamma; for gamma = g the smallest delta^2, "
                         "eta^2 are gamma_L/(2(mu - g beta_2)) and 1/(2(mu_K - g beta_1)), so "
                         "the bound is min_g N(g)/g, convex, solved by bisection "
                         "(jaxvs.analysis.theory.tightest)",
            "constants_nominal_plant": {k: float(np.asarray(v)) for k, v in vars(
                theory.constants(base)).items()},
            "headline": headline,
            "identity_dt_scaling": self.scaling,
            "points": report,
            "trends": self.trends(),
            "files": ["summary.json", "runs.npz", "theory_measured_vs_predicted.png",
                      "theory_envelopes.png"],
            "timings": self.timings,
        }

    def write(self, out, *, run_info=None):
        """Write ``summary.json`` (``run_info`` beside it), ``runs.npz`` (the per-run
        summaries, ``[point, run]``), ``theory_measured_vs_predicted.png`` and
        ``theory_envelopes.png`` into the folder ``out``."""
        from .._io import savefig, write_json, write_npz
        from ..plots import theory as theory_plots

        out = Path(out)
        pts, curves = self.points, self.curves
        payload = np.asarray(self.plants.plant.payload)
        t0 = time.perf_counter()
        fig = theory_plots.measured_vs_predicted(
            {label: {k: np.where(f, np.nan, s[k]) for k in s} for label, _, _, _, s, f in pts})
        savefig(fig, out / "theory_measured_vs_predicted.png", dpi=120)
        fig = theory_plots.envelopes(curves["t"], curves["V"], curves["env"], curves["env_r"],
                                     curves["eps"], curves["eps_paper"],
                                     labels=[f"run {i} (payload {payload[i]:.2f} kg)"
                                             for i in range(len(curves["V"]))])
        savefig(fig, out / "theory_envelopes.png", dpi=120)
        self.timings["plots_s"] = time.perf_counter() - t0
        names = list(pts[0][4])
        write_npz(out / "runs.npz", labels=np.array([p[0] for p in pts]), payload=payload,
                  beta_1=self.betas["beta_1"], lam_H=self.betas["lam_H"],
                  failed=np.stack([p[5] for p in pts]),
                  **{k: np.stack([p[4][k] for p in pts]) for k in names if k != "failed"})
        self.timings["total_s"] = time.perf_counter() - self.t_start
        write_json(out / "summary.json", {**self.summary(), "run_info": run_info})


def sweep_batches(base, model, runs, *, seed=0):
    """``(plants, [(point, batch)])``: ``runs`` true plants of ``model`` around ``base``
    (float64, unbatched) and the batch of every sweep point (:func:`sweep_points`), each
    validated and checked to lie within Section 5 (:func:`jaxvs.analysis.theory.check_scenario`)
    before anything is simulated; a :class:`~jaxvs.JaxvsError` names the point."""
    from ..errors import JaxvsError
    from ..sim.batch import validate_batch
    from . import theory

    plants = model.sample(base, seed, np.arange(runs))
    out = []
    for point in sweep_points():
        b = with_gains(plants, point[3])
        try:
            validate_batch(b)
            theory.check_scenario(b)
        except JaxvsError as exc:
            raise type(exc)(f"sweep point {point[0]}: {exc}") from exc
        out.append((point, b))
    return plants, out


def theory_sweep(base, model, runs, *, seed=0, save_every=10, chunk=CHUNK, progress=True,
                 make=None) -> TheorySweep:
    """Simulate and analyse the sweep (module docstring): ``runs`` plants of ``model`` (an
    :class:`~jaxvs.studies.uncertainty.UncertaintyModel`, e.g.
    :func:`jaxvs.studies.plant_model`) around ``base`` (float64, the Section 5 loop) at every
    sweep point, trajectories saved every ``save_every`` steps, ``chunk`` runs per compiled
    call; first :func:`identity_scaling` of the preset ``make``. Everything is validated
    before the first compiled call (:func:`sweep_batches`)."""
    import jax
    from .._progress import bar as progress_bar

    from ..sim import rollout
    from . import theory

    t_start = time.perf_counter()
    plants, batches = sweep_batches(base, model, runs, seed=seed)
    timings = {}
    t0 = time.perf_counter()
    scaling = identity_scaling(make)
    timings["identity_scaling_s"] = time.perf_counter() - t0

    sim = jax.jit(jax.vmap(lambda s: rollout.simulate(s, save_every=save_every)))
    per_point, curves, betas = [], None, None
    t0 = time.perf_counter()
    for (label, axis, value, g), batch in progress_bar(batches, desc="theory check",
                                                       unit="point", show=progress):
        t1 = time.perf_counter()
        parts = []
        for lo in range(0, runs, chunk):
            part = jax.tree_util.tree_map(lambda a: a[lo:lo + chunk], batch)
            rs = sim(part)
            an = theory.analyze_batch(rs, part)
            s = {k: np.asarray(getattr(an.summary, k)) for k in vars(an.summary)}
            s["failed"] = s["failed"] | (np.asarray(rs.metrics.status) != 0)
            s["beta_1"] = np.asarray(an.constants.beta_1)
            s["lam_H"] = np.asarray(an.constants.lam_H)
            parts.append(s)
            if label == "nominal" and lo == 0:
                k = min(N_ENVELOPE_RUNS, runs)
                tr = an.trace
                curves = dict(t=np.asarray(tr.t[0]), V=np.asarray(tr.V[:k]),
                              env=np.asarray(an.bound.envelope[:k]),
                              env_r=np.asarray(an.bound_restart.envelope[:k]),
                              eps=np.asarray(tr.eps[:k]),
                              eps_paper=np.asarray(tr.eps_paper[:k]))
            del rs, an
        s = {k: np.concatenate([p[k] for p in parts]) for k in parts[0]}
        if label == "nominal":
            betas = dict(beta_1=s["beta_1"], lam_H=s["lam_H"])
        failed = s.pop("failed")
        s.pop("beta_1"), s.pop("lam_H")
        per_point.append((label, axis, value, g, s, failed))
        timings[f"point {label} s"] = time.perf_counter() - t1
    timings["sweep_s"] = time.perf_counter() - t0
    return TheorySweep(base=base, plants=plants, model=model, seed=int(seed),
                       save_every=int(save_every), points=per_point, betas=betas,
                       curves=curves, scaling=scaling, timings=timings, t_start=t_start)
