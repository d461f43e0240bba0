"""Atomic result files and the run facts written beside them."""

from __future__ import annotations

import json
import os
import platform
import socket
import sys
import tempfile
import time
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


def check_out_dir(out, what="--out") -> Path:
    """Make sure ``out`` is (or can be made) a writable folder: create it, then create and
    remove a temporary file in it. Raises :class:`~jaxvs.errors.StudyError` naming ``what``
    (the option or argument) and the reason; returns the path."""
    from .errors import StudyError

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
    return path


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
