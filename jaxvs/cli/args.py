"""The command-line pieces every script of ``sweeps/`` shares: one parser preamble, the
common options, their checks, the start of JAX, the output folder and the exit codes.

A script is flags plus library calls (docs/bad_inputs.md states what each bad input gets)::

    p = args.parser("monte_carlo.py", __doc__, out="results/monte_carlo", chunk=250,
                    scenarios=("paper", "realistic"))
    p.add_argument("--runs", type=args.integer(1), default=1000, help="...")
    a = args.parse(p, argv)        # every value and the options together: exit 2
    is_main = args.start(a)        # host devices, jax.distributed, x64, matplotlib Agg
    with args.errors(a):           # bad input exit 2, file error 1, Ctrl-C 130
        base = args.scenario(a)    # --scenario, --duration/--dt/--dtype, validated
        out = args.prepare_out(a, command="monte_carlo")  # --out checked, locked, marked
        ...                        # the study: jaxvs.studies, jaxvs.tuning, jaxvs.analysis

Every option is checked before anything is simulated: a value while it is parsed (the
argument types below; argparse's ``PROG: error: argument --OPT: ...`` after the usage line,
exit 2), the options together next (:func:`parse`, same form), then the scenario, the output
folder and the study before the first compiled call (``error: ...``, exit 2, from
:func:`errors`).

``--scenario NAME`` builds ``getattr(jaxvs, SCENARIOS[NAME])(**changes)`` from the one
registry of presets, :data:`jaxvs.presets.SCENARIOS` (re-exported here): a preset added to
:mod:`jaxvs` later is one line of that table.
"""

from __future__ import annotations

import argparse
import contextlib
import os
import sys
import warnings
import zlib
from pathlib import Path

from .._checks import CHUNK_MAX, RUNS_MAX, SEED_MAX  # noqa: F401 (--chunk, --runs, --seed)
from .cache import add_flag as add_cache_flag
from .cache import enable as enable_cache
from ..presets import (CONTROL_UPDATES, SCENARIOS, control_update,  # noqa: F401
                       make_scenario, preset, with_hardware)
from ..studies.reports import plural  # noqa: F401 (counts in words, for the scripts)
from .types import (chunk_size, integer, integers, names, nonnegative, number,  # noqa: F401
                    numbers, positive, runs, seed)


# --- the parser preamble and the common options -------------------------------------------------

def _out(p, default, help):
    p.add_argument("--out", default=default, help=help or (
        "output folder of its own (new, empty or an earlier run's), created if needed; must "
        "be writable; locked while the command runs (default: %(default)s)"))


def _seed(p, default, help):
    p.add_argument("--seed", type=seed, default=0 if default is None else default,
                   help=help or f"PRNG seed of the study, 0 to {SEED_MAX} (default: %(default)s)")


def _chunk(p, default, help):
    p.add_argument("--chunk", type=chunk_size(), default=default, help=help or (
        f"runs per chunk, at most {CHUNK_MAX}: bounds memory; one npz per chunk (default: "
        f"%(default)s)"))


def _duration(p, default, help):
    p.add_argument("--duration", type=positive, default=20.0 if default is None else default,
                   help=help or "simulated time per run, s, a whole number of --dt steps "
                                "(default: the paper's %(default)g s)")


def _dt(p, default, help):
    p.add_argument("--dt", type=positive, default=1e-3 if default is None else default,
                   help=help or "RK4 step, s (default: %(default)g)")


def _dtype(p, default, help):
    p.add_argument("--dtype", choices=("float32", "float64"), default=default or "float32",
                   help=help or "simulation precision (default: %(default)s)")


def _zone_margin(p, default, help):
    p.add_argument("--zone-margin", type=nonnegative, default=0.01 if default is None else
                   default, help=help or "a run entered the obstacle zone if min clearance "
                                         "< r - margin, m (default: %(default)g)")


def _check_step(p, default, help):
    p.add_argument("--check-step", type=integer(2, allowed=(0,)), default=default or 4,
                   metavar="F", help=help or (
                       "re-run the failed runs (and a grid's best point) with dt/F, F >= 2, to "
                       "tell integrator-limited failures (step_limited) from controller "
                       "limits (controller_divergence); 0: skip, failures are not_checked "
                       "(default: %(default)s)"))


def _resume(p, default, help):
    g = p.add_mutually_exclusive_group()
    g.add_argument("--resume", action="store_true",
                   help="continue from the chunks saved in --out (config must match)")
    g.add_argument("--overwrite", action="store_true",
                   help="discard chunks saved in --out by an earlier study and start over")


def _max_chunks(p, default, help):
    p.add_argument("--max-chunks", type=integer(0), default=None,
                   help=help or "stop after this many new chunks (then --resume); for testing")


def _no_progress(p, default, help):
    p.add_argument("--no-progress", action="store_true", help=help or "no progress bar")


def _no_plots(p, default, help):
    p.add_argument("--no-plots", action="store_true", help=help or "skip the PNG figures")


def _host_devices(p, default, help):
    p.add_argument("--host-devices", type=integer(1), default=os.cpu_count() or 1,
                   metavar="N", help=help or (
                       "on a CPU, split the batch over N host devices (XLA's own threads use "
                       "few of the cores; ignored on accelerators and when XLA_FLAGS already "
                       "sets the count) (default: the number of cores, %(default)s)"))


def _distributed(p, default, help):
    g = p.add_argument_group("multi-host (jax.distributed)")
    g.add_argument("--distributed", action="store_true",
                   help="call jax.distributed.initialize() first (one process per host; the "
                        "batch is split over all hosts' devices, process 0 writes --out; every "
                        "process gets the same options but --process-id)")
    g.add_argument("--coordinator", default=None, metavar="HOST:PORT",
                   help="coordinator address (process 0's host)")
    g.add_argument("--num-processes", type=integer(1), default=None)
    g.add_argument("--process-id", type=integer(0), default=None)
    g.add_argument("--distributed-timeout", type=number(0, strict=True), default=None,
                   metavar="S", help="give up after S seconds when not every process has "
                   "connected (default: the environment variable JAXVS_DISTRIBUTED_TIMEOUT, "
                   "else 300)")


def _scheduler(p, default, help):
    g = p.add_argument_group("a Dask cluster (pip install -e '.[cluster]')")
    g.add_argument("--scheduler", default=None, metavar="ADDRESS", help=help or (
        "run the chunks as tasks of the Dask scheduler at ADDRESS (tcp://HOST:8786): its "
        "workers simulate, this process writes --out and shows progress; every worker needs "
        "this jaxvs, jax and jaxlib (checked first); not with --distributed "
        "(docs/guides/monte_carlo.md)"))


def _control_update(p, default, help):
    p.add_argument("--control-update", choices=CONTROL_UPDATES, default=default,
                   help=help or (
                       "how a digital controller's states advance over a tick (static "
                       "Scenario.control_update, docs/model.md §11): rk4 (the law re-evaluated "
                       "at every RK4 stage), rk4_held (the adaptation input held at its tick "
                       "value) or euler (one forward-Euler step); a scenario with a digital "
                       "controller only (default: the scenario's, rk4)"))


OPTIONS = {"seed": _seed, "chunk": _chunk, "duration": _duration, "dt": _dt, "dtype": _dtype,
           "zone-margin": _zone_margin, "check-step": _check_step, "resume": _resume,
           "max-chunks": _max_chunks, "no-progress": _no_progress, "no-plots": _no_plots,
           "host-devices": _host_devices, "distributed": _distributed,
           "scheduler": _scheduler, "control-update": _control_update}
# The options of a study script (resumable chunks, several devices and processes).
STUDY = ("seed", "chunk", "duration", "dt", "dtype", "zone-margin", "check-step", "resume",
         "max-chunks", "no-progress", "no-plots", "host-devices", "distributed", "scheduler")


def parser(prog: str, doc: str, *, out: str, options=STUDY, scenarios=None, epilog=None,
           help=None, **defaults) -> argparse.ArgumentParser:
    """The parser of a script: ``prog``, its docstring's first paragraph as the description
    and the rest as the epilog (or ``epilog``), ``--out`` (default ``out``), ``--scenario``
    when ``scenarios`` (names of :data:`SCENARIOS`, the first the default) is given, then the
    common ``options`` (names of :data:`OPTIONS`, in that order; default :data:`STUDY`).
    ``defaults`` give an option's default (``chunk=250``, ``duration=30.0``), ``help``
    ``{option: text}`` replaces its help text."""
    head, _, rest = doc.strip().partition("\n\n")
    p = argparse.ArgumentParser(prog=prog, description=head,
                                epilog=rest if epilog is None else epilog,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    help = dict(help or {})
    _out(p, out, help.pop("out", None))
    add_cache_flag(p)
    if scenarios:
        bad = [s for s in scenarios if s not in SCENARIOS]
        if bad:
            raise ValueError(f"unknown scenario presets {bad}; presets: {', '.join(SCENARIOS)}")
        p.add_argument("--scenario", choices=tuple(scenarios), default=scenarios[0],
                       help=help.pop("scenario", None) or (
                           "the scenario preset (docs/model.md: paper §2–§8, realistic §11, "
                           "contour and wall §5, pattern §10, three_link §14) (default: "
                           "%(default)s)"))
    for name in options:
        OPTIONS[name](p, defaults.pop(name.replace("-", "_"), None), help.pop(name, None))
    if defaults or help:
        raise ValueError(f"defaults or help for options not added: "
                         f"{sorted(set(defaults) | set(help))}")
    return p


def parse(p: argparse.ArgumentParser, argv=None, checks=None):
    """Parse ``argv`` and check the options together, before any JAX work (no backend may
    start before :func:`start`): ``p.error`` (exit 2) on the first problem. First the static
    fields of the scenario (``--duration`` a whole number of ``--dt`` steps), then
    ``checks(args)``: ``[(bad, message)]`` of the script, then the distributed options. The
    rest of the scenario (e.g. a ``--dt`` too large for the filter poles) is
    :func:`scenario`'s."""
    args = p.parse_args(argv)
    if hasattr(args, "dt") and hasattr(args, "duration"):
        from ..errors import ScenarioError
        from ..sim.scenario import Scenario
        from ..sim.validation import validate_static

        try:
            validate_static(Scenario(duration=args.duration, dt=args.dt,
                                     dtype=getattr(args, "dtype", "float32")))
        except ScenarioError as exc:
            p.error(f"argument --duration/--dt: {exc}")
    problems = list(checks(args) if checks is not None else ())
    scheduler = getattr(args, "scheduler", None)
    if scheduler is not None:
        import importlib.util

        problems.append((getattr(args, "distributed", False),
                         "--scheduler and --distributed exclude each other: --distributed runs "
                         "one study over the devices of processes started together "
                         "(jax.distributed), --scheduler sends its chunks as tasks to the "
                         "workers of a Dask scheduler; give one of them"))
        problems.append((not scheduler.strip(), "argument --scheduler: give the scheduler's "
                                                "address, tcp://HOST:PORT"))
        problems.append((importlib.util.find_spec("distributed") is None,
                         "argument --scheduler: needs dask.distributed, which is not "
                         "installed: pip install -e '.[cluster]'"))
    if not getattr(args, "distributed", False):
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
            p.error(msg)
    return args


# --- the start ----------------------------------------------------------------------------------

def start(args, *, x64=None) -> bool:
    """Before any JAX work: turn on JAX's persistent compilation cache
    (:mod:`jaxvs.cli.cache`; off with ``--no-compile-cache``), set the CPU host-device count
    (``--host-devices``), start
    jax.distributed if asked (``--distributed``) and check that every process got the same
    options, enable x64 (``--dtype float64``, or ``x64=True``), select matplotlib's file-only
    backend and print a study's warnings as ``warning: ...``. Returns whether this is
    process 0."""
    n = getattr(args, "host_devices", 1)
    enable_cache(getattr(args, "no_compile_cache", False))  # before any compile (cli.cache)
    flags = os.environ.get("XLA_FLAGS", "")
    if n > 1 and "xla_force_host_platform_device_count" not in flags:
        flags = f"{flags} --xla_force_host_platform_device_count={n}".strip()
    os.environ["XLA_FLAGS"] = flags
    import jax

    if getattr(args, "distributed", False):
        from ..studies import init_distributed

        kw = {k: v for k, v in dict(coordinator_address=args.coordinator,
                                    num_processes=args.num_processes,
                                    process_id=args.process_id).items() if v is not None}
        init_distributed(timeout=args.distributed_timeout, **kw)
        _same_options(args)
    if x64 or (x64 is None and getattr(args, "dtype", None) == "float64"):
        jax.config.update("jax_enable_x64", True)
    import matplotlib

    matplotlib.use("Agg")  # files only, no screen; before any pyplot import
    format_warnings()
    return jax.process_index() == 0


def _same_options(args):
    """Every process must run the same study: compare a checksum of the options across
    processes (all but --process-id, --host-devices, whose default is the host's core count
    and which the engine checks as equal device counts, --no-progress and
    --distributed-timeout); all of them stop with the same message if they differ."""
    import numpy as np
    from jax.experimental import multihost_utils

    from ..studies.watchdog import collective

    local = ("process_id", "host_devices", "no_progress", "distributed_timeout",
             "no_compile_cache")
    opts = {k: v for k, v in sorted(vars(args).items()) if k not in local}
    crc = np.array([zlib.crc32(repr(opts).encode()) & 0x7FFFFFFF], np.int32)
    all_crc = np.asarray(collective(multihost_utils.process_allgather, crc, tiled=True))
    if len(set(all_crc.tolist())) > 1:
        fail("the processes were started with different options; give every process the "
             "same options (only --process-id differs)")


def format_warnings(prefix=""):
    """Print a :class:`~jaxvs.errors.StudyWarning` (a chunk set aside, a stale lock taken
    over) as one line ``{prefix}warning: ...``; other warnings as Python prints them."""
    from ..errors import StudyWarning

    plain = getattr(warnings.formatwarning, "_jaxvs_plain", warnings.formatwarning)

    def fmt(message, category, filename, lineno, line=None):
        if issubclass(category, StudyWarning):
            return f"{prefix}warning: {message}\n"
        return plain(message, category, filename, lineno, line)

    fmt._jaxvs_plain = plain
    warnings.formatwarning = fmt


# --- the scenario and the output folder ---------------------------------------------------------

def scenario(args, name=None, **changes):
    """The preset ``name`` (default ``--scenario``, else ``paper``) with ``--duration``,
    ``--dt``, ``--dtype`` and ``--control-update`` where the script has them, and
    ``changes``; validated (after :func:`start`: validation uses JAX). A
    :class:`~jaxvs.ScenarioError` names the options: ``--duration/--dt: ...``, or
    ``--control-update X: ...`` for a preset without a digital controller."""
    from ..errors import ScenarioError

    name = name or getattr(args, "scenario", "paper")
    kw = {k: getattr(args, k) for k in ("duration", "dt", "dtype") if hasattr(args, k)}
    try:
        sc = make_scenario(name, **{**kw, **changes})
    except ScenarioError as exc:
        raise ScenarioError(f"--duration/--dt: {exc}") from exc
    update = getattr(args, "control_update", None)
    if update is not None:
        sc = control_update(sc, update, f"--control-update {update}", name)
    return sc


def _take_over(args):
    """A stale lock is taken over with --resume or --overwrite; a script without them has
    nothing to resume and takes it over (with a warning)."""
    if hasattr(args, "resume"):
        return bool(args.resume or args.overwrite)
    return True


def prepare_out(args, what="--out", *, own=True, command=None) -> Path:
    """Check ``--out`` (a folder of its own, created if needed, writable, new or empty or
    made by ``command``, the script's name: :func:`jaxvs._io.claim_out_dir`), lock it until
    the script ends (a second command writing to it is refused, naming this one) and mark a
    new folder as ``command``'s, on process 0, and tell every process; raises
    :class:`~jaxvs.StudyError` (exit 2 under :func:`errors`). A stale lock (a crashed
    command's) is taken over with ``--resume`` or ``--overwrite`` and refused otherwise,
    saying so; a script without ``--resume`` takes it over with a warning. With ``own=False``
    (a folder of figures beside other files) the folder is only checked, not locked."""
    from .._io import check_out_dir, claim_out_dir
    from ..studies import on_main, watchdog

    path = getattr(args, what.lstrip("-").replace("-", "_"))
    if not own:  # a folder of files beside others (tune_gains.py --docs): no lock
        return check_out_dir(path, what, own=False)
    if not command:
        raise TypeError("prepare_out needs command=, the script's name (the folder's marker)")
    take_over = _take_over(args)

    def check():
        return str(claim_out_dir(path, what, take_over=take_over, command=command)), {}

    on_main(check)
    watchdog.set_out(path)
    return Path(path)


# --- running ------------------------------------------------------------------------------------

@contextlib.contextmanager
def errors(args):
    """Bad input inside the block becomes a one-line ``error: ...`` (exit 2); a file error a
    hint that the finished chunks are kept (exit 1; a script without ``--resume``: the error
    alone); Ctrl-C exit 130 with the same hint."""
    resumable = hasattr(args, "resume")
    out = getattr(args, "out", None)
    try:
        yield
    except ValueError as exc:  # every jaxvs input error (JaxvsError) is a ValueError
        fail(str(exc))
    except OSError as exc:
        fail(f"{exc}; the finished chunks are kept in {out}: fix this and rerun with --resume"
             if resumable else str(exc), code=1)
    except KeyboardInterrupt:
        print(f"\ninterrupted: finished chunks are saved in {out}; rerun with --resume"
              if resumable else f"\ninterrupted: {out} holds what was written before",
              file=sys.stderr)
        raise SystemExit(130)


def named(what, fn, *args, **kwargs):
    """``fn(*args, **kwargs)``; a jaxvs input error it raises is raised again (same class)
    with its message prefixed by ``what:`` (the option that gave the value)."""
    from ..errors import JaxvsError

    try:
        return fn(*args, **kwargs)
    except JaxvsError as exc:
        raise type(exc)(f"{what}: {exc}") from exc


def run_info(argv=None, **extra) -> dict:
    """Host, device and package facts (:func:`jaxvs._io.run_info`), ``extra`` (timings, s)
    and the arguments (``argv``, else ``sys.argv[1:]``)."""
    from .._io import run_info as facts

    return facts() | extra | {"argv": sys.argv[1:] if argv is None else list(argv)}


def heldout_seed(args, seed_max=SEED_MAX):
    """The checks of a tuner's ``--heldout-seed`` (default ``--seed + 1000``, set here), as
    ``[(bad, message)]`` for :func:`parse`."""
    if args.heldout_seed is None:
        args.heldout_seed = args.seed + 1000
        if args.heldout_seed > seed_max:
            return [(True, f"argument --heldout-seed: --seed + 1000 is above {seed_max}; give "
                           f"--heldout-seed")]
    return [(args.heldout_seed == args.seed,
             "argument --heldout-seed: must differ from --seed (held-out plants)")]


def plant_options(p, *, batch, heldout):
    """A tuner's plants: ``--batch`` training plants (default ``batch``), ``--heldout``
    held-out plants (default ``heldout``) and their ``--spread`` (%,
    :func:`jaxvs.tuning.plant_batch`)."""
    p.add_argument("--batch", type=chunk_size(), default=batch,
                   help="training plants per gradient step (default: %(default)s)")
    p.add_argument("--heldout", type=chunk_size(), default=heldout,
                   help="held-out plants (default: %(default)s)")
    p.add_argument("--spread", type=number(0, hi=99.0), default=20.0,
                   help="plant uncertainty, percent, 0 to 99 (uniform on m1, m2, lc1, lc2, I1, "
                        "I2; on a planar arm on every entry of plant.m, plant.lc, plant.I) "
                        "(default: %(default)g)")


# The largest --lr: in log-gain units a step of 10 multiplies a gain by e**10 = 22026, so a
# larger rate only throws the gains against their bounds (1e308 overflowed NumPy).
LR_MAX = 10.0


def optimizer_options(p, units="log-gain units"):
    """A tuner's ``--lr``, ``--schedule``, ``--clip`` and ``--mode``
    (:func:`jaxvs.tuning.tune`)."""
    p.add_argument("--lr", type=number(0, strict=True, hi=LR_MAX), default=0.1,
                   help=f"peak learning rate, {units}, in (0, {LR_MAX:g}] (default: "
                        f"%(default)g)")
    p.add_argument("--schedule", default="cosine", choices=("cosine", "warmup_cosine", "constant"),
                   help="learning-rate schedule (default: %(default)s)")
    p.add_argument("--clip", type=positive, default=1.0,
                   help="global gradient-norm clip (default: %(default)g)")
    p.add_argument("--mode", default="auto", choices=("auto", "reverse", "forward"),
                   help="reverse (checkpointed) or forward-mode gradients; auto: forward while "
                        "batch x tuned scalars <= 192 (default: %(default)s)")


def objective_options(p, remat="steps"):
    """A tuner's ``--checkpoint-every`` (in ``remat``: plant steps, or control ticks) and the
    objective's weights ``--w-ise``, ``--w-effort``, ``--w-zone``
    (:class:`jaxvs.tuning.Objective`)."""
    p.add_argument("--checkpoint-every", type=integer(0), default=None,
                   help=f"remat chunk ({remat}) for reverse mode; 0 = none (default: every "
                        f"step's state stored where the batch's take at most 256 MiB, else "
                        f"chunks of 250)")
    p.add_argument("--w-ise", type=nonnegative, default=1e-3,
                   help="weight of ISE, 1/(px^2 s) (default: %(default)g)")
    p.add_argument("--w-effort", type=nonnegative, default=1e-3,
                   help="weight of effort, 1/(N^2 m^2 s) (default: %(default)g)")
    p.add_argument("--w-zone", type=nonnegative, default=1e5,
                   help="weight of r-zone penalty, 1/(m^2 s) (default: %(default)g)")


def study_options(args) -> dict:
    """The keyword arguments every study takes from the common command-line options
    (``executor``: ``--scheduler``, None without)."""
    return dict(seed=args.seed, chunk=args.chunk, out_dir=args.out, resume=args.resume,
                overwrite=args.overwrite, max_chunks=args.max_chunks,
                progress=not args.no_progress, executor=executor(args))


def executor(args):
    """The executor of a script's studies: ``--scheduler`` (a Dask scheduler's address;
    jaxvs connects once per process), or None (this process's devices)."""
    return getattr(args, "scheduler", None)


def require_complete(*results):
    """Exit 3 with a hint when a study stopped early (``--max-chunks``)."""
    for res in results:
        if not res.complete:
            print(f"stopped after {plural(res.chunks_run, 'new chunk')} (--max-chunks); rerun "
                  f"with --resume", file=sys.stderr)
            raise SystemExit(3)


def command(prog: str, argv=None) -> str:
    """The command line as run (for ``run_info``): ``python sweeps/PROG ARGS``."""
    return " ".join(["python", f"sweeps/{prog}", *(sys.argv[1:] if argv is None else argv)])


def fail(msg, code=2):
    """Print ``error: msg`` to stderr and exit with ``code``."""
    print(f"error: {msg}", file=sys.stderr)
    raise SystemExit(code)
