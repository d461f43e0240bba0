#!/usr/bin/env python
"""Section 5 of the paper checked over a Monte Carlo sample of plants and a sweep of gains.

For every sweep point (one at a time around the paper's gains: K, Lambda, and the velocity
filter's bandwidth w with a double pole at -w, b0 = w², b1 = 2w) the same sample of true
plants (m1, m2, lc1, lc2, I1, I2 uniform ±20 %, a tip payload uniform in [0, 1] kg; the
controller's prior and everything else nominal) is simulated as one jax.vmap batch of
simulate (float64, RK4 1 ms) and analysed with jaxvs.analysis.theory: late-time V and |e| against
the predicted bounds of eq. (30), envelope violations, eps against the paper's eps_paper,
and how each moves with the gains, the filter and the inertia (Remark 2). Also measures how
the eq. (21) residual along the saved run scales with dt (nominal plant, 3.5 s).

Writes into --out: summary.json (config, seed, version, run_info, per sweep point and
trends), runs.npz (the per-run summaries, [point, run]), theory_measured_vs_predicted.png
and theory_envelopes.png.

    python sweeps/theory_check.py --out results/theory_check
    python sweeps/theory_check.py --out /tmp/tc --runs 8 --duration 6 --no-progress
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import SEED_MAX, fail, integer, number, own_out, seed  # noqa: E402

DT = 1e-3
K_VALUES = (50.0, 100.0, 200.0, 400.0)          # N m s/rad, K = k I (paper: 100)
LAMBDA_VALUES = (7.5, 15.0, 30.0)               # 1/s, Lambda = l I (paper: 15)
W_VALUES = (50.0, 100.0, 200.0, 400.0)          # rad/s, double pole at -w (paper: 200)
NOMINAL = dict(K=100.0, Lambda=15.0, w=200.0)
N_ENVELOPE_RUNS = 3
SCALING_DTS = (2e-3, 1e-3, 5e-4)
SCALING_HORIZON = 3.5
# Runs per jit(vmap) call: batches of --runs are split into chunks of at most CHUNK runs (the
# same compiled program for all; memory bounded by the saved trajectories of one chunk).
CHUNK = 64


def build_parser():
    p = argparse.ArgumentParser(prog="theory_check.py", description=__doc__.split("\n\n")[0],
                                epilog=__doc__.split("\n\n", 1)[1],
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--out", default="results/theory_check",
                   help="output folder of its own (new, empty or an earlier run's), created "
                        "if needed; must be writable; locked while the command runs "
                        "(default: %(default)s)")
    p.add_argument("--seed", type=seed, default=0,
                   help=f"PRNG seed of the plant sample, 0 to {SEED_MAX} (default: %(default)s)")
    p.add_argument("--runs", type=integer(1, 100_000), default=192,
                   help="plants in the Monte Carlo sample, simulated at every sweep point "
                        "(default: %(default)s)")
    p.add_argument("--duration", type=number(4.0, strict=True), default=20.0,
                   help="simulated time per run, s, a whole number of 1 ms steps, > 4 (past "
                        "the 2 s transient, with a late window) (default: %(default)g)")
    p.add_argument("--save-every", type=integer(1), default=10,
                   help="save (and analyse) every k-th state (default: %(default)s)")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    return p


def parse(argv=None):
    """The options, checked together (exit 2) before any JAX work."""
    p = build_parser()
    a = p.parse_args(argv)
    n = round(a.duration / DT)
    if abs(n * DT - a.duration) > 1e-9 * a.duration:
        p.error(f"argument --duration: must be a whole number of {DT * 1e3:g} ms steps, got "
                f"{a.duration:g}")
    if n // a.save_every < 40:
        p.error(f"argument --save-every: {a.save_every} leaves {n // a.save_every} saved "
                f"samples over {a.duration:g} s; at least 40 are needed (a late window of "
                f">= 10)")
    return a


def check_out(a):
    """The output folder (created, writable), before anything is simulated."""
    from jaxvs.errors import StudyError

    try:
        return own_out(a)
    except StudyError as exc:
        fail(str(exc))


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
    """The plant batch with the gains of sweep point ``g`` (every run)."""
    n = np.shape(batch.q0)[0]
    full = lambda a: np.broadcast_to(np.asarray(a, np.float64), (n, *np.shape(a))).copy()  # noqa
    w = g["w"]
    gains = batch.gains.replace(K=full(g["K"] * np.eye(2)), Lambda=full(g["Lambda"] * np.eye(2)),
                                b0=full(w * w), b1=full(2.0 * w))
    return batch.replace(gains=gains)


def stats(x):
    x = np.asarray(x, np.float64)
    f = x[np.isfinite(x)]
    if f.size == 0:
        return dict(n=0, median=None, min=None, max=None)
    return dict(n=int(f.size), median=float(np.median(f)), min=float(f.min()),
                max=float(f.max()), p05=float(np.percentile(f, 5)),
                p95=float(np.percentile(f, 95)))


def orders(pred, meas):
    """log10(predicted / measured) per run (NaN where either is not a positive number)."""
    pred, meas = np.asarray(pred, np.float64), np.asarray(meas, np.float64)
    ok = np.isfinite(pred) & np.isfinite(meas) & (pred > 0) & (meas > 0)
    return np.where(ok, np.log10(np.where(ok, pred, 1.0) / np.where(ok, meas, 1.0)), np.nan)


def spearman(x, y):
    x, y = np.asarray(x, np.float64), np.asarray(y, np.float64)
    ok = np.isfinite(x) & np.isfinite(y)
    if ok.sum() < 3:
        return None
    rx, ry = (np.argsort(np.argsort(a[ok])).astype(float) for a in (x, y))
    c = np.corrcoef(rx, ry)[0, 1]
    return None if not np.isfinite(c) else float(c)


def loglog_slope(x, y):
    x, y = np.asarray(x, np.float64), np.asarray(y, np.float64)
    ok = np.isfinite(x) & np.isfinite(y) & (x > 0) & (y > 0)
    if ok.sum() < 2 or np.ptp(np.log(x[ok])) == 0:
        return None
    return float(np.polyfit(np.log(x[ok]), np.log(y[ok]), 1)[0])


TREND_FIELDS = ("V_late", "V_nu_late", "envelope_late", "ultimate", "ultimate_restart",
                "e_late", "e_bound", "e_bound_restart", "eps_sup", "eps_late",
                "eps_gap_late", "gamma")


def point_report(s, failed):
    """Per-point statistics over the runs (failed runs excluded from the value stats)."""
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


def identity_scaling(jaxvs, theory):
    """Max |eq. 21 residual| with a finite-difference nu'' along the saved run (every step)
    on t in [0.2, 3.3] s, at three steps (nominal plant, refractory force, which stays off
    before the first approach at ~4 s), and the jvp residual."""
    out = []
    for dt in SCALING_DTS:
        sc = jaxvs.paper_scenario(dtype="float64", dt=dt, duration=SCALING_HORIZON)
        tr = theory.analyze(jaxvs.simulate(sc, save_every=1), sc).trace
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


def main(argv=None):
    args = parse(argv)
    out = check_out(args)
    t_start = time.perf_counter()

    import jax

    jax.config.update("jax_enable_x64", True)
    from tqdm.auto import tqdm

    import jaxvs
    from jaxvs.analysis import theory
    from jaxvs.plots import theory as theory_plots
    from jaxvs._io import run_info, savefig, write_json, write_npz
    from jaxvs.sim.scenario import scenario_to_dict
    from jaxvs.studies.uncertainty import UncertaintyModel, Uniform, validate_batch

    model = UncertaintyModel({**{f"plant.{k}": Uniform(20) for k in
                                 ("m1", "m2", "lc1", "lc2", "I1", "I2")},
                              "plant.payload": Uniform(low=0.0, high=1.0)})
    try:
        base = jaxvs.paper_scenario(duration=args.duration, dt=DT, dtype="float64")
        plants = model.sample(base, args.seed, np.arange(args.runs))
        points = sweep_points()
        batches = [with_gains(plants, g) for _, _, _, g in points]
        for (label, *_), b in zip(points, batches):
            try:
                validate_batch(b)
                theory.check_scenario(b)
            except jaxvs.JaxvsError as exc:
                fail(f"sweep point {label}: {exc}")
    except jaxvs.JaxvsError as exc:
        fail(str(exc))

    timings = {}
    t0 = time.perf_counter()
    scaling = identity_scaling(jaxvs, theory)
    timings["identity_scaling_s"] = time.perf_counter() - t0

    sim = jax.jit(jax.vmap(lambda s: jaxvs.simulate(s, save_every=args.save_every)))
    per_point, curves, betas = [], None, None
    t0 = time.perf_counter()
    for (label, axis, value, g), batch in tqdm(list(zip(points, batches)), desc="theory check",
                                               unit="point", disable=args.no_progress):
        t1 = time.perf_counter()
        parts = []
        for lo in range(0, args.runs, CHUNK):
            chunk = jax.tree_util.tree_map(lambda a: a[lo:lo + CHUNK], batch)
            rs = sim(chunk)
            an = theory.analyze_batch(rs, chunk)
            s = {k: np.asarray(getattr(an.summary, k)) for k in vars(an.summary)}
            s["failed"] = s["failed"] | (np.asarray(rs.metrics.status) != 0)
            s["beta_1"] = np.asarray(an.constants.beta_1)
            s["lam_H"] = np.asarray(an.constants.lam_H)
            parts.append(s)
            if label == "nominal" and lo == 0:
                k = min(N_ENVELOPE_RUNS, args.runs)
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

    payload = np.asarray(plants.plant.payload)
    report = {}
    for label, axis, value, g, s, failed in per_point:
        rep = point_report(s, failed)
        rep["gains"] = g
        rep["inertia"] = {f: {"spearman_beta_1": spearman(betas["beta_1"][~failed],
                                                          s[f][~failed]),
                              "loglog_slope_beta_1": loglog_slope(betas["beta_1"][~failed],
                                                                  s[f][~failed])}
                          for f in ("ultimate", "ultimate_restart", "V_late", "e_late",
                                    "eps_late", "e_bound_restart")}
        report[label] = rep

    trends = {}
    for axis in ("K", "Lambda", "w"):
        pts = [(g[axis], s, f) for _, _, _, g, s, f in per_point
               if all(g[k] == NOMINAL[k] for k in NOMINAL if k != axis)]
        pts.sort(key=lambda p: p[0])
        xs = [p[0] for p in pts]
        tr = {"values": xs}
        for f in TREND_FIELDS:
            med = [float(np.nanmedian(np.where(fl, np.nan, s[f]))) for _, s, fl in pts]
            tr[f] = dict(median=med, loglog_slope=loglog_slope(xs, med))
        trends[axis] = tr

    nom = report["nominal"]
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
                                                for *_, s, _ in per_point)),
        "max_time_fraction_eq30_violated": float(max(np.nanmax(s["frac_eq30_violated"])
                                                     for *_, s, _ in per_point)),
        "eps_gap_late_median": nom["eps_gap_late"]["median"],
        "residual_rel_max": float(max(np.nanmax(s["residual_rel"]) for *_, s, _ in per_point)),
        "dV_rel_max": float(max(np.nanmax(s["dV_rel"]) for *_, s, _ in per_point)),
        "identity_dt_order": scaling["order"],
    }

    t0 = time.perf_counter()
    fig = theory_plots.measured_vs_predicted(
        {label: {k: np.where(f, np.nan, s[k]) for k in s} for label, _, _, _, s, f in per_point})
    savefig(fig, out / "theory_measured_vs_predicted.png", dpi=120)
    fig = theory_plots.envelopes(curves["t"], curves["V"], curves["env"], curves["env_r"],
                                 curves["eps"], curves["eps_paper"],
                                 labels=[f"run {i} (payload {payload[i]:.2f} kg)"
                                         for i in range(len(curves["V"]))])
    savefig(fig, out / "theory_envelopes.png", dpi=120)
    timings["plots_s"] = time.perf_counter() - t0

    labels = [p[0] for p in per_point]
    names = list(per_point[0][4])
    write_npz(out / "runs.npz", labels=np.array(labels), payload=payload,
              beta_1=betas["beta_1"], lam_H=betas["lam_H"],
              failed=np.stack([p[5] for p in per_point]),
              **{k: np.stack([p[4][k] for p in per_point]) for k in names if k != "failed"})
    timings["total_s"] = time.perf_counter() - t_start
    summary = {
        "config": {"runs": args.runs, "seed": args.seed, "duration": args.duration,
                   "dt": DT, "save_every": args.save_every, "dtype": "float64",
                   "integrator": "rk4", "late_window": "last quarter of the run",
                   "chunk": CHUNK,
                   "t_restart": float(base.transient),
                   "sweep": {"K": K_VALUES, "Lambda": LAMBDA_VALUES, "w": W_VALUES,
                             "nominal": NOMINAL, "filter": "b0 = w^2, b1 = 2 w"},
                   "uncertainty": model.describe(),
                   "base_scenario": scenario_to_dict(base)},
        "seed": args.seed,
        "version": jaxvs.__version__,
        "delta_eta": "per run: minimise rho(T)/gamma; for gamma = g the smallest delta^2, "
                     "eta^2 are gamma_L/(2(mu - g beta_2)) and 1/(2(mu_K - g beta_1)), so the "
                     "bound is min_g N(g)/g, convex, solved by bisection "
                     "(jaxvs.analysis.theory.tightest)",
        "constants_nominal_plant": {k: float(np.asarray(v)) for k, v in vars(
            theory.constants(base)).items()},
        "headline": headline,
        "identity_dt_scaling": scaling,
        "points": report,
        "trends": trends,
        "files": ["summary.json", "runs.npz", "theory_measured_vs_predicted.png",
                  "theory_envelopes.png"],
        "timings": timings,
        "run_info": run_info(),
    }
    write_json(out / "summary.json", summary)
    if not args.no_progress:
        print(f"wrote {out}/summary.json ({timings['total_s']:.0f} s)", file=sys.stderr)
    return 0


if __name__ == "__main__":
    os.environ.setdefault("TF_CPP_MIN_LOG_LEVEL", "2")
    raise SystemExit(main())
