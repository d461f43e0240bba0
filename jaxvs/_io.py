"""Atomic result files, the output folder's checks, marker and lock, the code's fingerprint
and the run facts written beside them.

An output folder (``--out``, ``run_study(out_dir=...)``) is checked before any work
(:func:`check_out_dir`: a folder of its own, creatable, writable, new or empty or made by
jaxvs, no symbolic link in it) and locked while a command writes to it (:func:`lock_folder`):
an exclusive ``fcntl.flock`` on ``OUT/.jaxvs-lock``, which names its holder (pid, host, start
time, command). The kernel drops the lock when its process ends, however it ends; a holder
that ended without clearing the file (a crash, a kill) leaves a stale lock, which is
reported, never silently broken (docs/bad_inputs.md).

A folder jaxvs made carries its marker ``OUT/.jaxvs-folder.json``, ``{"command": ...,
"jaxvs": version, "created": UTC time}``, written when a command first claims the folder
(:func:`mark_folder`). jaxvs writes only into a folder that is new, empty (a lone lock file
counts as empty) or marked; a script only into a folder marked by itself (a Monte Carlo
folder is refused to the tuner, naming ``monte_carlo``). No link is followed out of the
folder: an entry of it (or of its ``chunks/``) that is a symbolic link is refused, the lock
is opened with ``O_NOFOLLOW`` and an atomic write replaces no link.
"""

from __future__ import annotations

import atexit
import contextlib
import fcntl
import functools
import hashlib
import json
import os
import platform
import socket
import stat
import sys
import tempfile
import time
import warnings
from pathlib import Path

import numpy as np


def _refuse_link(path):
    """Raise ``OSError`` when ``path`` is a symbolic link: jaxvs writes no file through one
    (``os.replace`` would replace the link, silently)."""
    if os.path.islink(path):
        raise OSError(f"{path} is a symbolic link (to {os.readlink(path)}); jaxvs writes no "
                      f"file through a link: remove the link")


def _atomic(path, write, mode):
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    _refuse_link(path)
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


# The files of an output folder. A folder is jaxvs's when it carries the marker MARKER_NAME
# (written when a command first claims it); a folder holding anything without the marker
# (the current directory of a project, a home folder, a user's own runs.csv) is refused, so
# that results never mix with other files and no file of the user's is overwritten.
LOCK_NAME = ".jaxvs-lock"
MARKER_NAME = ".jaxvs-folder.json"
LIBRARY_COMMAND = "run_study"  # the marker's command of a folder made by the library
# What jaxvs writes (to tell a user's files from a folder that looks like jaxvs's).
OUTPUT_SUFFIXES = (".json", ".csv", ".npz", ".png", ".nc")
OUTPUT_FOLDERS = ("chunks",)
_WRITE_CHECK = ".jaxvs-write-check-"


def _is_transient(entry):
    """An entry that does not make a folder non-empty: a lock file (a regular file, no link)
    and what an interrupted write check left."""
    if entry.is_symlink():
        return False
    return ((entry.name == LOCK_NAME and entry.is_file(follow_symlinks=False))
            or entry.name.startswith(_WRITE_CHECK))


def _looks_like_output(entry, depth=1):
    """Whether ``entry`` has a name and kind jaxvs writes (a sub-folder: its own entries do,
    ``depth`` levels down)."""
    name = entry.name
    if entry.is_dir(follow_symlinks=False):
        if name in OUTPUT_FOLDERS:
            return True
        return depth > 0 and all(_looks_like_output(e, depth - 1) or _is_transient(e)
                                 for e in os.scandir(entry.path))
    return entry.is_file(follow_symlinks=False) and (
        name.endswith(OUTPUT_SUFFIXES) or name == MARKER_NAME
        or (name.startswith(".") and name.endswith(".tmp")))  # left by an atomic write


def _links(path):
    """The entries of ``path`` and of ``path/chunks`` that are symbolic links (relative
    names, sorted)."""
    found = []
    for entry in sorted(os.scandir(path), key=lambda e: e.name):
        if entry.is_symlink():
            found.append(entry.name)
        elif entry.name in OUTPUT_FOLDERS and entry.is_dir(follow_symlinks=False):
            found += [f"{entry.name}/{e.name}" for e in
                      sorted(os.scandir(entry.path), key=lambda e: e.name) if e.is_symlink()]
    return found


def _open_nofollow(path, flags, mode=0o666):
    """``os.open`` that refuses a symbolic link (``O_NOFOLLOW``) and waits on no FIFO."""
    return os.open(path, flags | os.O_NOFOLLOW | getattr(os, "O_NONBLOCK", 0), mode)


def read_marker(folder, what="--out"):
    """The marker of ``folder`` (``{"command", "jaxvs", ...}``), or None when it has none.
    A marker that is a link, not a regular file or not a marker's JSON raises
    :class:`~jaxvs.errors.StudyError`."""
    from .errors import StudyError

    path = Path(folder) / MARKER_NAME
    try:
        fd = _open_nofollow(path, os.O_RDONLY)
    except FileNotFoundError:
        return None
    except OSError as exc:
        raise StudyError(f"{what} {folder}: cannot read its marker {MARKER_NAME} "
                         f"({exc.strerror or exc}); it is a link or unreadable: give another "
                         f"{what}") from exc
    try:
        if not stat.S_ISREG(os.fstat(fd).st_mode):
            raise StudyError(f"{what} {folder}: {MARKER_NAME} is not a regular file; give "
                             f"another {what}")
        raw = os.read(fd, 1 << 16)
    finally:
        os.close(fd)
    try:
        rec = json.loads(raw.decode())
    except (UnicodeDecodeError, ValueError):
        rec = None
    if not (isinstance(rec, dict) and isinstance(rec.get("command"), str) and rec["command"]):
        raise StudyError(f"{what} {folder}: {MARKER_NAME} is not the marker of a jaxvs folder "
                         f"(JSON with a \"command\"); jaxvs writes only into folders it made: "
                         f"give another {what}")
    return rec


def _made_by(rec):
    return f"{rec['command']} (jaxvs {rec.get('jaxvs', '?')})"


def _check_own(path, what, out, command):
    """The checks of a folder of its own (:func:`check_out_dir`)."""
    from .errors import StudyError

    here = " (the current directory)" if path.resolve() == Path.cwd() else ""
    links = _links(path)
    if links:
        target = os.readlink(path / links[0])
        more = f" (and {len(links) - 1} more)" if len(links) > 1 else ""
        raise StudyError(f"{what} {out}{here}: {links[0]} is a symbolic link (to {target})"
                         f"{more}; jaxvs follows no link out of its output folder: replace "
                         f"the link by the file or folder itself, or give another {what}")
    rec = read_marker(path, what)
    if rec is not None:
        if command is not None and rec["command"] != command:
            raise StudyError(f"{what} {out}{here}: a folder made by {_made_by(rec)}, not by "
                             f"{command}; the results of {command} go into a folder of their "
                             f"own: give a new or empty folder")
        return
    entries = sorted((e for e in os.scandir(path) if not _is_transient(e)),
                     key=lambda e: e.name)
    if not entries:
        return
    shown = lambda names: ", ".join(names[:5]) + (  # noqa: E731
        f", ... ({len(names)} entries)" if len(names) > 5 else "")
    names = [e.name + ("/" if e.is_dir(follow_symlinks=False) else "") for e in entries]
    foreign = [n for e, n in zip(entries, names) if not _looks_like_output(e)]
    if foreign:
        raise StudyError(f"{what} {out}{here}: holds files that no jaxvs command writes "
                         f"({shown(foreign)}); results go into a folder of their own: give a "
                         f"new or empty folder")
    raise StudyError(f"{what} {out}{here}: holds files ({shown(names)}) but no {MARKER_NAME}, "
                     f"the marker of a folder jaxvs made, so jaxvs does not write into it "
                     f"(your own files, or a folder of an earlier jaxvs, which wrote no "
                     f"marker: its study cannot be resumed by this one); give a new or empty "
                     f"folder, or move these files out")


def check_out_dir(out, what="--out", *, own=True, command=None) -> Path:
    """Make sure ``out`` is (or can be made) a writable folder: create it, then create and
    remove a temporary file in it. With ``own`` (an output folder of its own: results,
    chunks) it must be new, empty (a lone lock file counts as empty) or carry the marker of a
    folder jaxvs made (:data:`MARKER_NAME`; with ``command``, made by that command), never an
    empty path, and no entry of it or of its ``chunks/`` may be a symbolic link. Raises
    :class:`~jaxvs.errors.StudyError` naming ``what`` (the option or argument) and the
    reason; returns the path."""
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
        fd, tmp = tempfile.mkstemp(dir=path, prefix=_WRITE_CHECK)
        os.close(fd)
        os.unlink(tmp)
    except OSError as exc:
        raise StudyError(f"{what} {out}: the folder is not writable "
                         f"({exc.strerror or exc})") from exc
    if own:
        try:
            _check_own(path, what, out, command)
        except OSError as exc:
            raise StudyError(f"{what} {out}: cannot list the folder "
                             f"({exc.strerror or exc})") from exc
    return path


def mark_folder(folder, what="--out", *, command=None):
    """Write the marker of ``folder`` (``{"command": command or "run_study", "jaxvs":
    version, "created": UTC time}``) unless it has one; called with the folder's lock held.
    A marker of another command (written since the check) raises
    :class:`~jaxvs.errors.StudyError`. Returns the marker."""
    from ._version import __version__
    from .errors import StudyError

    rec = read_marker(folder, what)
    if rec is None:
        rec = {"command": command or LIBRARY_COMMAND, "jaxvs": __version__,
               "created": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime())}
        write_json(Path(folder) / MARKER_NAME, rec)
    elif command is not None and rec["command"] != command:
        raise StudyError(f"{what} {folder}: a folder made by {_made_by(rec)}, not by "
                         f"{command}; give a new or empty folder")
    return rec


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
        fd = _open_nofollow(path, os.O_RDWR | os.O_CREAT)
    except OSError as exc:
        link = " (it is a symbolic link: jaxvs follows no link out of its folder)" if (
            os.path.islink(path)) else ""
        raise StudyError(f"{what} {folder}: cannot create the lock file {LOCK_NAME} "
                         f"({exc.strerror or exc}){link}") from exc
    try:
        if not stat.S_ISREG(os.fstat(fd).st_mode):
            raise StudyError(f"{what} {folder}: the lock file {LOCK_NAME} is not a regular "
                             f"file; remove it, or give another {what}")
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


def claim_out_dir(out, what="--out", *, take_over=True, command=None) -> Path:
    """An output folder of a command: :func:`check_out_dir` (a folder of its own, created if
    needed, writable, new or empty or made by ``command``), then :func:`acquire_lock` until
    the process ends (``take_over``: a stale lock is taken over with a
    :class:`~jaxvs.errors.StudyWarning`; otherwise it is refused), then :func:`mark_folder`
    (a new folder gets the marker naming ``command``). Raises
    :class:`~jaxvs.errors.StudyError` naming ``what``; returns the path."""
    path = check_out_dir(out, what, command=command)
    key = acquire_lock(path, what, take_over=take_over)
    try:
        mark_folder(path, what, command=command)
    except BaseException:
        release_lock(key)
        raise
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


def source_fingerprint(root=None) -> str:
    """SHA-256 (hex) of a package's source: every ``*.py`` file under ``root`` (default: the
    installed ``jaxvs`` package), in the order of their relative paths, each as its path, its
    size and its bytes. An edit of any module changes it; a study records it (with the
    version) and a resume with another one is refused (docs/bad_inputs.md). Computed once per
    process for the installed package (:func:`code_identity`)."""
    root = Path(__file__).resolve().parent if root is None else Path(root)
    files = sorted((p.relative_to(root).as_posix(), p) for p in root.rglob("*.py")
                   if p.is_file())
    h = hashlib.sha256()
    for rel, p in files:
        data = p.read_bytes()
        h.update(f"{rel}\0{len(data)}\0".encode())
        h.update(data)
    return h.hexdigest()


@functools.lru_cache(maxsize=None)
def _own_fingerprint():
    return source_fingerprint()


def code_identity() -> dict:
    """The code a result comes from: ``{"jaxvs": version, "source_sha256": fingerprint}``
    (:func:`source_fingerprint` of the installed package, computed once per process)."""
    from ._version import __version__

    return {"jaxvs": __version__, "source_sha256": _own_fingerprint()}


def describe_code(code) -> str:
    """``jaxvs 0.1.0 (source 1a2b3c4d5e6f)`` for a :func:`code_identity`; what a folder of an
    earlier jaxvs, which recorded none, gets."""
    if not isinstance(code, dict):
        return "a jaxvs that recorded neither its version nor its source"
    return (f"jaxvs {code.get('jaxvs', '?')} (source "
            f"{str(code.get('source_sha256', '?'))[:12]})")


def run_info():
    """Host, device and package facts of this run (kept apart from results so that two runs
    of the same study compare equal outside this block)."""
    import jax
    import matplotlib
    import optax

    from ._version import __version__

    return {
        "jaxvs": __version__, "jaxvs_source_sha256": _own_fingerprint(),
        "jax": jax.__version__, "jaxlib": _version("jaxlib"),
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
