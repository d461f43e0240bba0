"""Shared command-line pieces of the sweep scripts.

Every option is checked before anything is simulated (docs/bad_inputs.md): a value as it is
parsed (the argument types below: argparse's ``error: argument --chunk: ...``, exit 2), the
options together and the output folder by :func:`check_args` / :func:`prepare_out` (``error:
...``, exit 2). Also: the common options, the distributed start, the matplotlib backend, the
error handling of a run, and the wording of counts.
"""

from __future__ import annotations

import argparse
import contextlib
import math
import os
import sys
import warnings
import zlib

SEED_MAX = 2**31 - 2  # seeds are uint32 PRNG keys; a study also uses seed + 1 (pixel noise)


# --- argument types: checked while parsing, before anything else -----------------------------

def integer(lo=None, hi=None, allowed=()):
    """An argparse type: an integer in ``[lo, hi]`` (or one of ``allowed``)."""
    def parse(text):
        try:
            v = int(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"must be an integer, got {text!r}") from None
        if v in allowed:
            return v
        if (lo is not None and v < lo) or (hi is not None and v > hi):
            rng = (f"in [{lo}, {hi}]" if lo is not None and hi is not None
                   else f">= {lo}" if lo is not None else f"<= {hi}")
            alt = f" or {' or '.join(map(str, allowed))}" if allowed else ""
            raise argparse.ArgumentTypeError(f"must be an integer {rng}{alt}, got {text!r}")
        return v
    parse.__name__ = "integer"
    return parse


def number(lo=None, *, strict=False, hi=None):
    """An argparse type: a finite number ``>= lo`` (``> lo`` with ``strict``), ``<= hi``."""
    def parse(text):
        try:
            v = float(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"must be a number, got {text!r}") from None
        if not math.isfinite(v):
            raise argparse.ArgumentTypeError(f"must be a finite number, got {text!r}")
        if lo is not None and (v <= lo if strict else v < lo):
            raise argparse.ArgumentTypeError(f"must be a number {'>' if strict else '>='} "
                                             f"{lo:g}, got {text!r}")
        if hi is not None and v > hi:
            raise argparse.ArgumentTypeError(f"must be a number <= {hi:g}, got {text!r}")
        return v
    parse.__name__ = "number"
    return parse


positive = number(0, strict=True)
nonnegative = number(0)
seed = integer(0, SEED_MAX)


def add_common_args(p: argparse.ArgumentParser, default_out: str, default_chunk: int):
    p.add_argument("--out", default=default_out,
                   help="output folder of its own (new, empty or an earlier run's), created "
                        "if needed; must be writable; locked while the command runs "
                        "(default: %(default)s)")
    p.add_argument("--seed", type=seed, default=0,
                   help=f"PRNG seed of the study, 0 to {SEED_MAX} (default: %(default)s)")
    p.add_argument("--chunk", type=integer(1), default=default_chunk,
                   help="runs per chunk: bounds memory; one npz per chunk (default: %(default)s)")
    p.add_argument("--duration", type=positive, default=20.0,
                   help="simulated time per run, s, a whole number of --dt steps (default: the "
                        "paper's %(default)g s)")
    p.add_argument("--dt", type=positive, default=1e-3, help="RK4 step, s (default: %(default)g)")
    p.add_argument("--dtype", choices=("float32", "float64"), default="float32",
                   help="simulation precision (default: %(default)s)")
    p.add_argument("--zone-margin", type=nonnegative, default=0.01,
                   help="a run entered the obstacle zone if min clearance < r - margin, m "
                        "(default: %(default)g)")
    p.add_argument("--check-step", type=integer(2, allowed=(0,)), default=4, metavar="F",
                   help="re-run the failed runs (and a grid's best point) with dt/F, F >= 2, to "
                        "tell integrator-limited failures (step_limited) from controller "
                        "limits (controller_divergence); 0: skip, failures are not_checked "
                        "(default: %(default)s)")
    g = p.add_mutually_exclusive_group()
    g.add_argument("--resume", action="store_true",
                   help="continue from the chunks saved in --out (config must match)")
    g.add_argument("--overwrite", action="store_true",
                   help="discard chunks saved in --out by an earlier study and start over")
    p.add_argument("--max-chunks", type=integer(0), default=None,
                   help="stop after this many new chunks (then --resume); for testing")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.add_argument("--no-plots", action="store_true", help="skip the PNG figures")
    p.add_argument("--host-devices", type=integer(1), default=os.cpu_count() or 1, metavar="N",
                   help="on a CPU, split the batch over N host devices (XLA's own threads use "
                        "few of the cores; ignored on accelerators and when XLA_FLAGS already "
                        "sets the count) (default: the number of cores, %(default)s)")
    g = p.add_argument_group("multi-host (jax.distributed)")
    g.add_argument("--distributed", action="store_true",
                   help="call jax.distributed.initialize() first (one process per host; the "
                        "batch is split over all hosts' devices, process 0 writes --out; every "
                        "process gets the same options but --process-id)")
    g.add_argument("--coordinator", default=None, metavar="HOST:PORT",
                   help="coordinator address (process 0's host)")
    g.add_argument("--num-processes", type=integer(1), default=None)
    g.add_argument("--process-id", type=integer(0), default=None)


def check_args(parser, args, extra=()):
    """Checks across options, before any JAX work (no backend may start before
    :func:`start`): ``parser.error`` (exit 2) on the first problem. First the static fields
    of the scenario (``--duration`` a whole number of ``--dt`` steps), then ``extra``:
    ``(bad, message)`` pairs of the script, then the distributed options. The rest of the
    scenario (e.g. a ``--dt`` too large for the filter poles) is :func:`scenario`'s."""
    import jaxvs
    from jaxvs.sim.validation import validate_static

    try:
        validate_static(jaxvs.Scenario(duration=args.duration, dt=args.dt, dtype=args.dtype))
    except jaxvs.ScenarioError as exc:
        parser.error(f"argument --duration/--dt: {exc}")
    problems = list(extra)
    if not args.distributed:  # (a script without the distributed options has none given)
        given = [o for o, v in (("--coordinator", getattr(args, "coordinator", None)),
                                ("--num-processes", getattr(args, "num_processes", None)),
                                ("--process-id", getattr(args, "process_id", None)))
                 if v is not None]
        problems.append((bool(given), f"{', '.join(given)} "
                                      f"{'needs' if len(given) == 1 else 'need'} --distributed"))
    else:
        c = args.coordinator
        host, sep, port = (c or "").rpartition(":")
        problems.append((c is not None and not (sep and host and port.isdigit()
                                                and 0 < int(port) < 65536),
                         f"--coordinator must be HOST:PORT, got {c!r}"))
        problems.append((args.num_processes is not None and args.process_id is not None
                         and args.process_id >= args.num_processes,
                         f"--process-id must be < --num-processes ({args.num_processes}), got "
                         f"{args.process_id}"))
    for bad, msg in problems:
        if bad:
            parser.error(msg)


def start(args):
    """Before any JAX work: set the CPU host-device count, start jax.distributed if asked and
    check that every process got the same options, enable x64 if asked, and select
    matplotlib's file-only backend. Returns whether this is process 0."""
    flags = os.environ.get("XLA_FLAGS", "")
    if args.host_devices > 1 and "xla_force_host_platform_device_count" not in flags:
        flags = f"{flags} --xla_force_host_platform_device_count={args.host_devices}".strip()
    os.environ["XLA_FLAGS"] = flags
    import jax

    if args.distributed:
        from jaxvs.studies import init_distributed

        kw = {k: v for k, v in dict(coordinator_address=args.coordinator,
                                    num_processes=args.num_processes,
                                    process_id=args.process_id).items() if v is not None}
        init_distributed(**kw)
        _same_options(args)
    if args.dtype == "float64":
        jax.config.update("jax_enable_x64", True)
    import matplotlib

    matplotlib.use("Agg")  # files only, no screen; before any pyplot import
    _format_study_warnings()
    return jax.process_index() == 0


def _same_options(args):
    """Every process must run the same study: compare a checksum of the options across
    processes (all but --process-id, --host-devices, whose default is the host's core count
    and which the engine checks as equal device counts, and --no-progress); all of them stop
    with the same message if they differ."""
    import numpy as np
    from jax.experimental import multihost_utils

    from jaxvs.studies.watchdog import collective

    local = ("process_id", "host_devices", "no_progress")
    opts = {k: v for k, v in sorted(vars(args).items()) if k not in local}
    crc = np.array([zlib.crc32(repr(opts).encode()) & 0x7FFFFFFF], np.int32)
    all_crc = np.asarray(collective(multihost_utils.process_allgather, crc, tiled=True))
    if len(set(all_crc.tolist())) > 1:
        fail("the processes were started with different options; give every process the "
             "same options (only --process-id differs)")


def _format_study_warnings():
    from jaxvs.studies import StudyWarning

    plain = warnings.formatwarning

    def fmt(message, category, filename, lineno, line=None):
        if issubclass(category, StudyWarning):
            return f"warning: {message}\n"
        return plain(message, category, filename, lineno, line)

    warnings.formatwarning = fmt


def prepare_out(args):
    """Check ``--out`` (a folder of its own, created if needed, writable) and lock it until
    the script ends (a second command writing to it is refused, naming this one) on process
    0, and tell every process; raises ``StudyError`` (exit 2 under :func:`script_errors`).
    A stale lock (a crashed command's) is taken over with ``--resume`` or ``--overwrite``
    and refused otherwise, saying so."""
    from pathlib import Path

    from jaxvs._io import acquire_lock, check_out_dir
    from jaxvs.studies import on_main, watchdog

    take_over = bool(getattr(args, "resume", False) or getattr(args, "overwrite", False))

    def check():
        out = check_out_dir(args.out, "--out")
        acquire_lock(out, "--out", take_over=take_over)
        return str(out), {}

    on_main(check)
    watchdog.set_out(args.out)
    return Path(args.out)


def own_out(args, what="--out"):
    """For a script of one process without resumable state: check ``--out`` (as
    :func:`prepare_out`) and lock it until the script ends (a stale lock is taken over with
    a warning: there is nothing to resume)."""
    from jaxvs._io import acquire_lock, check_out_dir

    _format_study_warnings()
    out = check_out_dir(getattr(args, what.lstrip("-").replace("-", "_")), what)
    acquire_lock(out, what, take_over=True)
    return out


def scenario(args):
    """The paper scenario of ``--duration``, ``--dt``, ``--dtype``, validated (after
    :func:`start`: validation uses JAX); a ``ScenarioError`` naming the options."""
    import jaxvs

    try:
        return jaxvs.paper_scenario(duration=args.duration, dt=args.dt, dtype=args.dtype)
    except jaxvs.ScenarioError as exc:
        raise jaxvs.ScenarioError(f"--duration/--dt: {exc}") from exc


@contextlib.contextmanager
def script_errors(args):
    """Bad input inside the block becomes a one-line error (exit 2), a file error after the
    study a hint that the chunks are kept (exit 1), and Ctrl-C a hint to ``--resume``
    (exit 130)."""
    try:
        yield
    except ValueError as exc:  # every jaxvs input error (JaxvsError) is a ValueError
        fail(str(exc))
    except OSError as exc:
        fail(f"{exc}; the finished chunks are kept in {args.out}: fix this and rerun with "
             f"--resume", code=1)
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
        print(f"stopped after {plural(res.chunks_run, 'new chunk')} (--max-chunks); rerun "
              f"with --resume", file=sys.stderr)
        raise SystemExit(3)


def plural(n, word, words=None):
    """``"1 run"``, ``"53 runs"``."""
    return f"{n} {word if n == 1 else (words or word + 's')}"


def fail(msg, code=2):
    print(f"error: {msg}", file=sys.stderr)
    raise SystemExit(code)
