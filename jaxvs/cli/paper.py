"""Command line: ``jaxvs paper --out DIR`` reproduces the paper's Section 6 simulation.

The model, its defaults and the metrics are described in docs/model.md (§2–§8).
Exit codes: 0 the run succeeded, 1 the run diverged (its metrics.json, trajectory.npz and
figures are still written), 2 bad input (nothing was simulated).
"""

from __future__ import annotations

import argparse
import math
import sys
import time
from pathlib import Path

from .args import integer


class UsageError(Exception):
    """Bad command-line input; the message names the option."""


def _check_out_dir(out) -> Path:
    """Make sure ``out`` is (or can be made) a writable folder of its own and lock it until
    the command ends (:func:`jaxvs._io.claim_out_dir`; a stale lock left by a crashed run is
    taken over with a warning). Raises :class:`UsageError` naming ``--out``."""
    import warnings

    from .._io import claim_out_dir
    from ..errors import StudyError, StudyWarning

    try:
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always", StudyWarning)
            path = claim_out_dir(out, "--out", take_over=True, command="paper")
    except StudyError as exc:
        raise UsageError(str(exc)) from exc
    for w in caught:
        print(f"jaxvs: warning: {w.message}", file=sys.stderr)
    return path


def _scenario(args):
    """The validated paper scenario of the options (raises ``UsageError``)."""
    from ..errors import JaxvsError
    from .args import make_scenario

    if args.save_every < 1:
        raise UsageError(f"--save-every must be an integer >= 1, got {args.save_every}")
    for name in ("duration", "dt"):
        v = getattr(args, name)
        if not math.isfinite(v) or v <= 0:
            raise UsageError(f"--{name} must be a positive finite number of seconds, got {v:g}")
    try:
        kw = dict(duration=args.duration, dt=args.dt, dtype=args.dtype)
        if args.force_mode:  # else the preset's own (refractory; attractive: contour, wall)
            kw["force_mode"] = args.force_mode
        sc = make_scenario(args.scenario, **kw)
    except JaxvsError as exc:
        raise UsageError(str(exc)) from exc
    if args.save_every > sc.n_steps:
        raise UsageError(f"--save-every must be at most the number of steps "
                         f"(--duration / --dt = {sc.n_steps}), got {args.save_every}")
    return sc


def _float_or_none(v):
    v = float(v)
    return v if math.isfinite(v) else None


def _fmt(v, spec):
    """``format(v, spec)``, or ``n/a`` for a missing (non-finite) value."""
    return "n/a" if v is None else format(v, spec)


def _paper(args) -> int:
    # Everything the options decide is checked before JAX compiles anything.
    import jax

    if args.dtype == "float64":
        jax.config.update("jax_enable_x64", True)
    from .cache import enable

    enable(args.no_compile_cache)  # the second run compiles nothing (jaxvs.cli.cache)
    sc = _scenario(args)
    out = _check_out_dir(args.out)

    import numpy as np

    from .._version import __version__
    from .._io import run_info, write_json, write_npz
    from ..plots.paper import paper_figures
    from .._speed import compiler_options
    from ..sim.rollout import METRIC_NAMES, TRAJECTORY_FIELDS, simulate
    from ..sim.scenario import scenario_to_dict
    from ..sim.status import describe_status

    t0 = time.perf_counter()
    compiled = jax.jit(simulate, static_argnames=("save_every",)).lower(
        sc, save_every=args.save_every).compile(compiler_options=compiler_options())
    t1 = time.perf_counter()
    ro = jax.block_until_ready(compiled(sc))
    t2 = time.perf_counter()
    ro = jax.tree_util.tree_map(np.asarray, ro)

    m = ro.metrics
    status = int(m.status)
    t_fail = _float_or_none(m.t_fail)  # None when the run did not fail
    transient = float(sc.transient)
    metrics = {k: _float_or_none(getattr(m, k)) for k in METRIC_NAMES if k != "status"}
    # The max |e| window t >= transient is empty (or the final sample only) when the run
    # is not longer than the transient or failed before it: no honest value to report.
    window_ok = sc.duration > transient and (t_fail is None or t_fail > transient)
    if not window_ok:
        metrics["max_err"] = None
    metrics["status"] = status
    metrics["status_text"] = describe_status(status)
    metrics["t_fail"] = t_fail
    e = np.linalg.norm(np.asarray(ro.xi_err, np.float64), axis=-1)
    finite = np.flatnonzero(np.isfinite(e))
    metrics["final_err"] = float(e[-1]) if status == 0 and len(e) else None
    if status != 0 and finite.size:
        metrics["last_finite_sample_t"] = float(ro.t[finite[-1]])
        metrics["last_finite_sample_err"] = float(e[finite[-1]])
    r = float(sc.obstacle.r)
    clearance = metrics["min_clearance"]
    metrics["zone_intrusion"] = None if clearance is None else max(0.0, r - clearance)

    # The law's final parameter estimate (None for a law without one).
    estimate = sc.controller.estimate(ro.final.controller)
    estimate = None if estimate is None else np.asarray(estimate, np.float64)

    # Data first: a plotting problem must not lose the results.
    write_npz(out / "trajectory.npz", **{k: getattr(ro, k) for k in TRAJECTORY_FIELDS})
    write_json(out / "metrics.json", {
        "metrics": metrics, "theta_hat_final": None if estimate is None else estimate.tolist(),
        "config": scenario_to_dict(sc), "save_every": args.save_every, "seed": None,
        "version": __version__,
        "run_info": {**run_info(), "compile_s": t1 - t0, "run_s": t2 - t1}})
    paths = paper_figures(ro, sc, out)

    span = "" if status == 0 else f" up to the failure at {t_fail:g} s"
    print(f"jaxvs {__version__} {args.scenario} scenario: {sc.duration:g} s, dt {sc.dt:g} s "
          f"{sc.integrator.upper()}, {sc.dtype}, force {sc.force_mode}; "
          f"compile {t1 - t0:.1f} s, run {t2 - t1:.2f} s (model: docs/model.md)")
    print(f"  status               {metrics['status_text']} (code {status})")
    if metrics["max_err"] is not None:
        err = f"{metrics['max_err']:.3f} px"
    elif sc.duration <= transient:
        err = f"n/a (run not longer than the {transient:g} s transient)"
    else:
        err = f"n/a (run diverged before the {transient:g} s transient)"
    final = (f" (final {metrics['final_err']:.3f} px)" if metrics["final_err"] is not None
             else "")
    print(f"  max |e| after {transient:g} s  {err}{final}")
    if clearance is not None:
        print(f"  min clearance        {clearance:.4f} m (r = {r:g} m, "
              f"intrusion {1000 * metrics['zone_intrusion']:.1f} mm){span}")
    print(f"  max |tau|            {_fmt(metrics['max_tau'], '.1f')} N m "
          f"(over every step{span})")
    print(f"  param error          {_fmt(metrics['param_error'], '.3f')} (relative, "
          f"{'final' if status == 0 else 'at the failure'})")
    print(f"  wrote {len(paths)} figures, metrics.json, trajectory.npz to {out}")
    if status != 0:
        print(f"jaxvs: the run diverged at t = {t_fail:g} s ({metrics['status_text']}); "
              f"metrics cover 0 to {t_fail:g} s, trajectory samples after it are NaN "
              f"(docs/model.md §8.5)", file=sys.stderr)
        return 1
    return 0


def build_parser() -> argparse.ArgumentParser:
    """The ``jaxvs`` argument parser."""
    parser = argparse.ArgumentParser(
        prog="jaxvs", description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = parser.add_subparsers(dest="command", required=True)
    p = sub.add_parser(
        "paper", help="run the paper's Section 6 simulation, write figures and metrics",
        description="Run the paper's Section 6 simulation (docs/model.md §2–§8 give the model "
                    "and its defaults) and write fig2–fig5, torques.png, metrics.json and "
                    "trajectory.npz into --out. Exit 0 ok, 1 the run diverged (results are "
                    "still written), 2 bad input (nothing simulated).")
    p.add_argument("--out", default="out/paper",
                   help="output folder of its own (new, empty or an earlier run's), created if "
                        "needed; must be writable; locked while the command runs (default "
                        "out/paper)")
    p.add_argument("--dtype", default="float64", choices=("float32", "float64"),
                   help="floating-point precision (default float64)")
    p.add_argument("--duration", type=float, default=20.0,
                   help="simulated time in s, a whole number of --dt steps (default 20; "
                        "docs/model.md §8.2)")
    p.add_argument("--dt", type=float, default=1e-3,
                   help="RK4 step in s (default 1e-3); must keep the filter poles inside "
                        "RK4's stability region, dt < 0.0139 s with the paper's gains "
                        "(docs/model.md §8.3)")
    p.add_argument("--save-every", type=integer(), default=10,
                   help="keep every k-th step for the figures and trajectory.npz, "
                        "1 <= k <= number of steps (default 10); the metrics use every step")
    p.add_argument("--force-mode", default=None,
                   choices=("refractory", "attractive", "off"),
                   help="fictitious force of eq. 1 (docs/model.md §5; default refractory, "
                        "attractive for --scenario contour and wall)")
    p.add_argument("--scenario", default="paper",
                   choices=("paper", "pattern", "contour", "wall", "three_link"),
                   help="paper: the Section 6 run; pattern: four feature points in a 4 cm "
                        "square and the least-squares law (docs/model.md §10); contour: "
                        "contour tracking with the attractive force around a circular "
                        "obstacle of radius 0.12 m; wall: contour tracking along a straight "
                        "wall, the object moving back and forth along it (docs/model.md §5); "
                        "three_link: the paper's task on a planar three-link arm with two "
                        "feature points (docs/model.md §14; the path figure draws the links) "
                        "(default paper)")
    from .cache import add_flag

    add_flag(p)
    p.set_defaults(func=_paper)
    return parser


def main(argv=None) -> int:
    """Entry point of the ``jaxvs`` console command."""
    args = build_parser().parse_args(argv)
    try:
        return args.func(args)
    except UsageError as exc:  # bad input: a clear message, no traceback, nothing simulated
        print(f"jaxvs: error: {exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
