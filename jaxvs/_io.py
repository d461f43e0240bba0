"""Atomic result files, the output folder's checks and lock, and the run facts written
beside them.

An output folder (``--out``, ``run_study(out_dir=...)``) is checked before any work
(:func:`check_out_dir`: a folder of its own, creatable, writable) and locked while a command
writes to it (:func:`lock_folder`): an exclusive ``fcntl.flock`` on ``OUT/.jaxvs-lock``,
which names its holder (pid, host, start time, command). The kernel drops the lock when its
process ends, however it ends; a holder that ended without clearing the file (a crash, a
kill) leaves a stale lock, which is reported, never silently broken (docs/bad_inputs.md).
"""

from __future__ import annotations

import atexit
import contextlib
import fcntl
import json
import os
import platform
import socket
import sys
import tempfile
import time
import warnings
from pathlib import Path

import numpy as np


def _atomic(path, write, mode):
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        with os.fdopen(fd, mode) as fh:
            write(fh)
            fh.flush()
            os.fsync(fh.fileno())
        umask = os.umask(0)
        os.umask(umask)
        os.chmod(tmp, 0o666 & ~umask)  # mkstemp creates 0600; give the usual permissions
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise
    return path


def _jsonable(obj):
    if isinstance(obj, dict):
        return {str(k): _jsonable(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_jsonable(v) for v in obj]
    if isinstance(obj, (np.ndarray, np.generic)) or hasattr(obj, "__array__"):
        a = np.asarray(obj)
        return _jsonable(a.tolist()) if a.ndim else _jsonable(a.item())
    if isinstance(obj, float) and np.isnan(obj):
        return None  # JSON has no NaN: a missing value (null)
    if isinstance(obj, float) and not np.isfinite(obj):
        return str(obj)  # JSON has no inf: "inf" / "-inf" (an unbounded limit)
    return obj


# What a jaxvs command writes into its output folder: a folder holding anything else (the
# current directory of a project, a home folder) is refused, so that results never mix with
# other files. A folder that holds the lock file was an output folder before.
LOCK_NAME = ".jaxvs-lock"
OUTPUT_SUFFIXES = (".json", ".csv", ".npz", ".png")
OUTPUT_FOLDERS = ("chunks",)


def _foreign(path, depth=1):
    """The entries of the folder ``path`` that no jaxvs command writes (sorted names; a
    sub-folder counts as jaxvs's if its own entries do, ``depth`` levels down)."""
    if (path / LOCK_NAME).exists():
        return []
    bad = []
    for entry in sorted(path.iterdir()):
        name = entry.name
        if entry.is_dir() and not entry.is_symlink():
            if name in OUTPUT_FOLDERS or (depth > 0 and not _foreign(entry, depth - 1)):
                continue
        elif entry.is_file() and (name.endswith(OUTPUT_SUFFIXES) or (
                name.startswith(".") and name.endswith(".tmp"))):  # left by an atomic write
            continue
        bad.append(name + ("/" if entry.is_dir() else ""))
    return bad


def check_out_dir(out, what="--out", *, own=True) -> Path:
    """Make sure ``out`` is (or can be made) a writable folder: create it, then create and
    remove a temporary file in it. With ``own`` (an output folder of its own: results,
    chunks) it must be new, empty or hold only what jaxvs writes (``.json``, ``.csv``,
    ``.npz``, ``.png`` files, ``chunks/``, study sub-folders, or the lock file of an earlier
    command), never an empty path. Raises :class:`~jaxvs.errors.StudyError` naming ``what``
    (the option or argument) and the reason; returns the path."""
    from .errors import StudyError

    if isinstance(out, bytes) or not isinstance(out, (str, os.PathLike)):
        raise StudyError(f"{what} must be a folder path (str or pathlib.Path), got "
                         f"{type(out).__name__} {out!r}")
    if not str(os.fspath(out)).strip():
        raise StudyError(f"{what} {os.fspath(out)!r}: an empty path; give the folder for the "
                         f"results (an empty path would write them into the current "
                         f"directory)")
    if "\0" in os.fspath(out):
        raise StudyError(f"{what} {os.fspath(out)!r}: a path cannot hold a NUL character (\\0)")
    path = Path(out)
    if path.exists() and not path.is_dir():
        raise StudyError(f"{what} {out}: exists and is not a folder")
    try:
        path.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise StudyError(f"{what} {out}: cannot create the folder "
                         f"({exc.strerror or exc})") from exc
    try:
        fd, tmp = tempfile.mkstemp(dir=path, prefix=".jaxvs-write-check-")
        os.close(fd)
        os.unlink(tmp)
    except OSError as exc:
        raise StudyError(f"{what} {out}: the folder is not writable "
                         f"({exc.strerror or exc})") from exc
    if own:
        try:
            bad = _foreign(path)
        except OSError as exc:
            raise StudyError(f"{what} {out}: cannot list the folder "
                             f"({exc.strerror or exc})") from exc
        if bad:
            here = " (the current directory)" if path.resolve() == Path.cwd() else ""
            shown = ", ".join(bad[:5]) + (f", ... ({len(bad)} entries)" if len(bad) > 5 else "")
            raise StudyError(f"{what} {out}{here}: holds files that no jaxvs command writes "
                             f"({shown}); results go into a folder of their own: give a new "
                             f"or empty folder")
    return path


# --- the folder lock --------------------------------------------------------------------------

_HELD = {}  # real path of a locked folder -> [file descriptor, count]


def _holder(fd):
    """The holder record of a lock file (``{}`` when empty or unreadable)."""
    try:
        raw = os.pread(fd, 4096, 0)
        rec = json.loads(raw.decode()) if raw.strip() else {}
    except (OSError, ValueError):
        return {}
    return rec if isinstance(rec, dict) else {}


def _describe(rec):
    cmd = f", command {rec['command']}" if rec.get("command") else ""
    return (f"pid {rec.get('pid', '?')} on host {rec.get('host', '?')}, started "
            f"{rec.get('started', '?')}{cmd}")


def _pid_alive(pid):
    try:
        os.kill(int(pid), 0)
    except ProcessLookupError:
        return False
    except (PermissionError, ValueError, TypeError, OverflowError):
        return True  # exists (another user's), or not a pid we can check
    return True


def _acquire(folder, what, take_over):
    from .errors import StudyError, StudyWarning

    path = Path(folder) / LOCK_NAME
    try:
        fd = os.open(path, os.O_RDWR | os.O_CREAT, 0o666)
    except OSError as exc:
        raise StudyError(f"{what} {folder}: cannot create the lock file {LOCK_NAME} "
                         f"({exc.strerror or exc})") from exc
    try:
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            rec = {}
            for _ in range(20):  # a holder that has just locked writes its record at once
                rec = _holder(fd)
                if rec:
                    break
                time.sleep(0.05)
            who = _describe(rec) if rec else "a process that is just starting"
            raise StudyError(f"{what} {folder}: another command is writing to this folder "
                             f"({who}); wait for it to end, or give another {what}") from None
        except OSError as exc:
            raise StudyError(f"{what} {folder}: cannot lock the folder (its file system "
                             f"does not support file locks: {exc.strerror or exc})") from exc
        old = _holder(fd)
        if old:  # no process holds the lock, yet a holder did not clear it: it crashed
            same = old.get("host") == socket.gethostname()
            gone = ("that process no longer runs" if same and not _pid_alive(old.get("pid"))
                    else "no process holds its lock now")
            msg = (f"{what} {folder}: a command ({_describe(old)}) ended without releasing "
                   f"the folder's lock ({gone}: it crashed or was killed)")
            if not take_over:
                raise StudyError(f"{msg}; what it finished is kept: rerun with --resume "
                                 f"(resume=True), which checks every chunk file and "
                                 f"continues, or with --overwrite (overwrite=True) to start "
                                 f"over")
            warnings.warn(f"{msg}; taking the lock over", StudyWarning, stacklevel=4)
        rec = {"pid": os.getpid(), "host": socket.gethostname(),
               "started": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
               "command": " ".join(sys.argv)[:500]}
        os.ftruncate(fd, 0)
        os.pwrite(fd, (json.dumps(rec) + "\n").encode(), 0)
        os.fsync(fd)
    except BaseException:
        os.close(fd)  # also drops the flock
        raise
    return fd


def _release(key):
    fd, count = _HELD[key]
    if count > 1:
        _HELD[key][1] -= 1
        return
    del _HELD[key]
    try:
        os.ftruncate(fd, 0)  # a cleared file: the next holder sees a clean release
    finally:
        os.close(fd)


def acquire_lock(folder, what="--out", *, take_over=False):
    """Lock the output folder ``folder`` (exclusive, for this process; re-entrant): returns
    the key to :func:`release_lock`. A folder locked by another process raises
    :class:`~jaxvs.errors.StudyError` naming the holder (pid, host, start time, command). A
    stale lock (its holder ended without releasing it: a crash or a kill) raises, saying
    how to go on, unless ``take_over`` (a resume or an overwrite: then a
    :class:`~jaxvs.errors.StudyWarning` names the old holder)."""
    key = os.path.realpath(folder)
    if key in _HELD:
        _HELD[key][1] += 1
    else:
        _HELD[key] = [_acquire(folder, what, take_over), 1]
    return key


def release_lock(key):
    """Release one :func:`acquire_lock` of this process (the last one clears the lock)."""
    if key in _HELD:
        _release(key)


def claim_out_dir(out, what="--out", *, take_over=True) -> Path:
    """An output folder of a command: :func:`check_out_dir` (a folder of its own, created if
    needed, writable), then :func:`acquire_lock` until the process ends (``take_over``: a
    stale lock is taken over with a :class:`~jaxvs.errors.StudyWarning`; otherwise it is
    refused). Raises :class:`~jaxvs.errors.StudyError` naming ``what``; returns the path."""
    path = check_out_dir(out, what)
    acquire_lock(path, what, take_over=take_over)
    return path


@contextlib.contextmanager
def lock_folder(folder, what="--out", *, take_over=False):
    """:func:`acquire_lock` for the block."""
    key = acquire_lock(folder, what, take_over=take_over)
    try:
        yield Path(folder)
    finally:
        release_lock(key)


@atexit.register
def release_all_locks():
    """Release every lock this process holds (at exit, and before a forced exit)."""
    for key in list(_HELD):
        _HELD[key][1] = 1
        try:
            _release(key)
        except OSError:
            pass


def write_json(path, obj):
    """Write ``obj`` as JSON to ``path`` atomically (temporary file, then rename)."""
    text = json.dumps(_jsonable(obj), indent=2, sort_keys=False)
    return _atomic(path, lambda fh: fh.write(text + "\n"), "w")


def write_npz(path, **arrays):
    """Write arrays to an ``.npz`` file atomically."""
    return _atomic(path, lambda fh: np.savez(fh, **{k: np.asarray(v) for k, v in arrays.items()}),
                   "wb")


def write_text(path, text):
    """Write text atomically."""
    return _atomic(path, lambda fh: fh.write(text), "w")


def savefig(fig, path, **kwargs):
    """Save a matplotlib figure atomically (PNG unless the suffix says otherwise)."""
    fmt = Path(path).suffix.lstrip(".") or "png"
    return _atomic(path, lambda fh: fig.savefig(fh, format=fmt, **kwargs), "wb")


def run_info():
    """Host, device and package facts of this run (kept apart from results so that two runs
    of the same study compare equal outside this block)."""
    import jax
    import matplotlib
    import optax

    from . import __version__

    return {
        "jaxvs": __version__, "jax": jax.__version__, "jaxlib": _version("jaxlib"),
        "numpy": np.__version__, "optax": optax.__version__, "matplotlib": matplotlib.__version__,
        "python": sys.version.split()[0], "platform": platform.platform(),
        "host": socket.gethostname(), "cpu_count": os.cpu_count(),
        "backend": jax.default_backend(), "devices": [str(d) for d in jax.devices()],
        "process_count": jax.process_count(), "x64": bool(jax.config.jax_enable_x64),
        "time_utc": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
    }


def _version(name):
    from importlib.metadata import PackageNotFoundError, version

    try:
        return version(name)
    except PackageNotFoundError:
        return None
