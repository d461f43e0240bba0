"""Shared command-line pieces of the sweep scripts (argument groups, distributed start, the
matplotlib backend, error handling)."""

from __future__ import annotations

import argparse
import contextlib
import os
import sys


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
                   help="re-run the failed runs (and a grid's best point) with dt/F to tell "
                        "integrator-limited failures (step_limited) from controller limits "
                        "(controller_divergence); 0: skip, failures are not_checked "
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
    enable x64 if asked, and select matplotlib's file-only backend."""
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
    import matplotlib

    matplotlib.use("Agg")  # files only, no screen; before any pyplot import
    return jax.process_index() == 0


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
