"""Command line: ``jaxvs paper --out DIR`` reproduces the paper's Section 6 simulation."""

from __future__ import annotations

import argparse
import sys
import time


def _paper(args) -> int:
    import jax

    if args.dtype == "float64":
        jax.config.update("jax_enable_x64", True)
    import numpy as np

    from . import __version__, paper_scenario, simulate
    from ._io import run_info, write_json, write_npz
    from .plots import paper_figures
    from .rollout import describe_status
    from .scenario import scenario_to_dict

    sc = paper_scenario(duration=args.duration, dt=args.dt, dtype=args.dtype,
                        force_mode=args.force_mode)
    t0 = time.perf_counter()
    compiled = jax.jit(simulate, static_argnames=("save_every",)).lower(
        sc, save_every=args.save_every).compile()
    t1 = time.perf_counter()
    ro = jax.block_until_ready(compiled(sc))
    t2 = time.perf_counter()
    m = ro.metrics
    metrics = {k: float(getattr(m, k)) for k in ("ise", "effort", "zone_penalty", "max_err",
                                                "min_clearance", "max_tau", "param_error",
                                                "t_fail")}
    metrics["status"] = int(m.status)
    metrics["status_text"] = describe_status(int(m.status))
    e = np.linalg.norm(np.asarray(ro.xi_err), axis=-1)
    metrics["final_err"] = float(e[-1])
    metrics["zone_intrusion"] = max(0.0, float(sc.obstacle.r) - metrics["min_clearance"])
    paths = paper_figures(ro, sc, args.out)
    write_npz(f"{args.out}/trajectory.npz", **{k: getattr(ro, k) for k in (
        "t", "q", "dq", "theta_hat", "xi", "xi_err", "xi_o", "ee", "target", "tau", "clearance")})
    write_json(f"{args.out}/metrics.json", {
        "metrics": metrics, "theta_hat_final": np.asarray(ro.final.theta_hat).tolist(),
        "config": scenario_to_dict(sc), "save_every": args.save_every, "seed": None,
        "version": __version__,
        "run_info": {**run_info(), "compile_s": t1 - t0, "run_s": t2 - t1}})
    print(f"jaxvs {__version__} paper scenario: {sc.duration:g} s, dt {sc.dt:g} s RK4, "
          f"{sc.dtype}, force {sc.force_mode}; compile {t1 - t0:.1f} s, run {t2 - t1:.2f} s")
    print(f"  status               {metrics['status_text']}")
    print(f"  max |e| after {float(sc.transient):g} s  {metrics['max_err']:.3f} px "
          f"(final {metrics['final_err']:.3f} px)")
    print(f"  min clearance        {metrics['min_clearance']:.4f} m (r = {float(sc.obstacle.r):g} m,"
          f" intrusion {1000 * metrics['zone_intrusion']:.1f} mm)")
    print(f"  max |tau|            {metrics['max_tau']:.1f} N m")
    print(f"  param error          {metrics['param_error']:.3f} (relative, final)")
    print(f"  wrote {len(paths)} figures, metrics.json, trajectory.npz to {args.out}")
    return 0 if metrics["status"] == 0 else 1


def main(argv=None) -> int:
    """Entry point of the ``jaxvs`` console command."""
    parser = argparse.ArgumentParser(prog="jaxvs", description=__doc__)
    sub = parser.add_subparsers(dest="command", required=True)
    p = sub.add_parser("paper", help="run the paper's Section 6 simulation, write figures")
    p.add_argument("--out", default="out/paper", help="output directory (default out/paper)")
    p.add_argument("--dtype", default="float64", choices=("float32", "float64"))
    p.add_argument("--duration", type=float, default=20.0, help="seconds (default 20)")
    p.add_argument("--dt", type=float, default=1e-3, help="RK4 step in s (default 1e-3)")
    p.add_argument("--save-every", type=int, default=10,
                   help="keep every k-th step for the figures (default 10)")
    p.add_argument("--force-mode", default="refractory",
                   choices=("refractory", "attractive", "off"))
    p.set_defaults(func=_paper)
    args = parser.parse_args(argv)
    try:
        return args.func(args)
    except ValueError as exc:  # invalid scenario: a clear message, no traceback
        print(f"jaxvs: error: {exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
