"""Shared command-line pieces of the sweep scripts (argument groups, distributed start,
the default uncertainty model, summary writing)."""

from __future__ import annotations

import argparse
import contextlib
import os
import sys

import numpy as np


def add_common_args(p: argparse.ArgumentParser, default_out: str, default_chunk: int):
    p.add_argument("--out", default=default_out, help="output directory (default: %(default)s)")
    p.add_argument("--seed", type=int, default=0, help="PRNG seed of the study (default: 0)")
    p.add_argument("--chunk", type=int, default=default_chunk,
                   help="runs per chunk: bounds memory; one npz per chunk (default: %(default)s)")
    p.add_argument("--duration", type=float, default=20.0,
                   help="simulated time per run, s (default: the paper's 20 s)")
    p.add_argument("--dt", type=float, default=1e-3, help="RK4 step, s (default: 1e-3)")
    p.add_argument("--dtype", choices=("float32", "float64"), default="float32",
                   help="simulation precision (default: float32)")
    p.add_argument("--zone-margin", type=float, default=0.01,
                   help="a run entered the obstacle zone if min clearance < r - margin, m "
                        "(default: 0.01)")
    p.add_argument("--check-step", type=int, default=4, metavar="F",
                   help="re-run the diverged runs (and a grid's best point) with dt/F to tell "
                        "integrator-limited results from controller limits (0: skip) "
                        "(default: 4)")
    p.add_argument("--resume", action="store_true",
                   help="continue from the chunks saved in --out (config must match)")
    p.add_argument("--overwrite", action="store_true",
                   help="discard chunks saved in --out by an earlier study and start over")
    p.add_argument("--max-chunks", type=int, default=None,
                   help="stop after this many new chunks (then --resume); for testing")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.add_argument("--no-plots", action="store_true", help="skip the PNG figures")
    p.add_argument("--host-devices", type=int, default=os.cpu_count() or 1, metavar="N",
                   help="on a CPU, split the batch over N host devices (XLA's own threads use "
                        "few of the cores; ignored on accelerators and when XLA_FLAGS already "
                        "sets the count) (default: the number of cores, %(default)s)")
    g = p.add_argument_group("multi-host (jax.distributed)")
    g.add_argument("--distributed", action="store_true",
                   help="call jax.distributed.initialize() first (one process per host; the "
                        "batch is sharded over all hosts' devices, process 0 writes --out)")
    g.add_argument("--coordinator", default=None, help="coordinator address host:port")
    g.add_argument("--num-processes", type=int, default=None)
    g.add_argument("--process-id", type=int, default=None)


def start(args):
    """Before any JAX work: set the CPU host-device count, start jax.distributed if asked,
    and enable x64 if asked."""
    if args.host_devices < 1:
        fail("--host-devices must be >= 1")
    flags = os.environ.get("XLA_FLAGS", "")
    if args.host_devices > 1 and "xla_force_host_platform_device_count" not in flags:
        os.environ["XLA_FLAGS"] = (
            f"{flags} --xla_force_host_platform_device_count={args.host_devices}".strip())
    import jax

    if args.distributed:
        from jaxvs.studies import init_distributed

        kw = {k: v for k, v in dict(coordinator_address=args.coordinator,
                                    num_processes=args.num_processes,
                                    process_id=args.process_id).items() if v is not None}
        init_distributed(**kw)
    if args.dtype == "float64":
        jax.config.update("jax_enable_x64", True)
    return jax.process_index() == 0


def default_model(spread: float = 1.0):
    """The default uncertainty of the paper scenario (spreads times ``spread``).

    True plant: each of m1, m2, lc1, lc2, I1, I2 uniform ±20 %, a tip payload uniform in
    [0, 1] kg; the controller's theta_hat(0) uniform in [0.6, 1.4] theta (about 40 %
    uncertainty, SPEC §7); initial joints normal, 3 deg; object path centre normal 1 cm,
    radius ±10 %, speed ±20 %; obstacle centre normal 1 cm; true camera depth ±10 % and
    scale log-normal 5 % (the controller keeps the nominal camera: calibration error).
    """
    from jaxvs import Plant, theta_from_plant
    from jaxvs.uncertainty import LogNormal, Normal, Uniform, UncertaintyModel

    s = float(spread)
    theta = np.asarray(theta_from_plant(Plant()), np.float64)
    d = {f"plant.{k}": Uniform(20 * s) for k in ("m1", "m2", "lc1", "lc2", "I1", "I2")}
    d.update({
        "plant.payload": Uniform(low=0.0, high=1.0 * s),
        "theta_hat0": Uniform(low=(1 - 0.4 * s) * theta, high=(1 + 0.4 * s) * theta),
        "q0": Normal(np.radians(3.0) * s),
        "path.center": Normal(0.01 * s),
        "path.radius": Uniform(10 * s),
        "path.omega": Uniform(20 * s),
        "obstacle.center": Normal(0.01 * s),
        "camera.depth": Uniform(10 * s),
        "camera.scale": LogNormal(0.05 * s),
    })
    return UncertaintyModel(d)


@contextlib.contextmanager
def script_errors(args):
    """Bad input inside the block becomes a one-line error (exit 2) and Ctrl-C a hint to
    ``--resume`` (exit 130)."""
    from jaxvs import ScenarioError

    try:
        yield
    except (ValueError, ScenarioError) as exc:
        fail(str(exc))
    except KeyboardInterrupt:
        print(f"\ninterrupted: finished chunks are saved in {args.out}; rerun with --resume",
              file=sys.stderr)
        raise SystemExit(130)


def study_options(args) -> dict:
    """The keyword arguments every study takes from the common command-line options."""
    return dict(seed=args.seed, chunk=args.chunk, out_dir=args.out, resume=args.resume,
                overwrite=args.overwrite, max_chunks=args.max_chunks,
                progress=not args.no_progress)


def require_complete(res):
    """Exit 3 with a hint when a study stopped early (``--max-chunks``)."""
    if not res.complete:
        print(f"stopped after {res.chunks_run} new chunks (--max-chunks); rerun with --resume",
              file=sys.stderr)
        raise SystemExit(3)


def fail(msg, code=2):
    print(f"error: {msg}", file=sys.stderr)
    raise SystemExit(code)
