"""JAX's persistent compilation cache for the ``jaxvs`` command and the scripts in
``sweeps/``: on by default, so that the second run of the same study (or the same ``jaxvs
paper``) compiles nothing: every program is read from the cache instead (a forward program
compiles in a few seconds on a 2-core CPU, a gradient in ten or more).

Where: ``$JAXVS_COMPILATION_CACHE`` when it is a folder, else
``$XDG_CACHE_HOME/jaxvs/jit`` (``~/.cache/jaxvs/jit``): a folder of jaxvs's own. A cache
folder set for JAX itself (``JAX_COMPILATION_CACHE_DIR``, or ``jax_compilation_cache_dir``)
is used instead, as it is. Off: ``--no-compile-cache`` (every script and ``jaxvs paper``) or
``JAXVS_COMPILATION_CACHE=0`` (also ``off``, ``false``, ``no``). The library itself (``import
jaxvs``) never turns the cache on: that is the caller's choice (``jax.config.update(
"jax_compilation_cache_dir", ...)``).

JAX keys an entry by the program, the compiler options, the backend and the jax/jaxlib
versions, so a changed jaxvs or jax compiles afresh and an entry is never wrong; the folder
only grows (delete it to reclaim the space).
"""

from __future__ import annotations

import os

OFF = ("0", "off", "false", "no")


def default_dir() -> str:
    """The cache folder when none is set: ``$XDG_CACHE_HOME/jaxvs/jit``."""
    base = os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
    return os.path.join(base, "jaxvs", "jit")


def enable(disabled: bool = False) -> str | None:
    """Turn JAX's persistent compilation cache on (module docstring) unless ``disabled``
    (``--no-compile-cache``) or ``JAXVS_COMPILATION_CACHE`` says off; returns the folder
    used, or None. In jaxvs's own folder programs of any compile time are kept (the second
    run compiles nothing); a folder set for JAX itself keeps JAX's thresholds (this process's
    other programs, a test session's, are not all written because a command ran).
    Call before the first compiled call."""
    env = os.environ.get("JAXVS_COMPILATION_CACHE", "").strip()
    if disabled or env.lower() in OFF:
        return None
    import jax

    current = jax.config.jax_compilation_cache_dir
    if current:  # the user's own cache for JAX: used with JAX's settings, as they are
        return current
    path = os.path.expanduser(env) if env else default_dir()
    try:
        os.makedirs(path, exist_ok=True)
    except OSError:
        return None  # a read-only home: run without the cache
    jax.config.update("jax_compilation_cache_dir", path)
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.0)
    jax.config.update("jax_persistent_cache_min_entry_size_bytes", 0)
    return path


def add_flag(parser) -> None:
    """``--no-compile-cache`` on ``parser`` (an argparse parser)."""
    parser.add_argument("--no-compile-cache", action="store_true",
                        help="do not read or write JAX's persistent compilation cache (on by "
                             "default: $JAXVS_COMPILATION_CACHE, else ~/.cache/jaxvs/jit; "
                             "JAXVS_COMPILATION_CACHE=0 also turns it off)")
