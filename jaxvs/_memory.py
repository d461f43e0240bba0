"""Compiled programs and the process's memory mappings.

On Linux each compiled closed loop holds about 450 memory mappings of its process (its
machine code and data, mapped section by section by XLA's CPU compiler), and a process may
hold at most ``vm.max_map_count`` of them (65 530 by default). JAX keeps every program it
compiled while its function lives, so a long-lived process that compiles many distinct
programs (a notebook trying static variants, a worker running a whole test suite) reaches
the limit; the next compilation then fails inside LLVM (``Cannot allocate memory``) and the
process dies of a segmentation fault. Checked: a process brought to 100 mappings below the
limit and then compiling one closed loop died so; with 5 000 left it compiled and ran.

:func:`ensure_room`, called by jaxvs before it compiles or runs a program (a concrete
``simulate``, a study's executables, ``simulate_runs``, a sensitivity analysis, the tuner's
value and gradient), releases every compiled program when fewer than :data:`RESERVE`
mappings are left (counted at most once per :data:`INTERVAL` seconds), with a warning: the
programs are compiled again when next used (from JAX's persistent cache when one is set).
Elsewhere than Linux (no ``/proc``) nothing is counted and nothing is released.
"""

from __future__ import annotations

import gc
import time
import warnings

import jax

# Mappings kept free: about 35 closed loops of ~450, or a few gradient programs (larger).
RESERVE = 16_000
# Seconds between two counts: reading /proc/self/maps cost 2.7 ms at ~1 000 mappings (beside
# another job), more with more, too much for every call of a tuning loop; a program takes
# seconds to compile, so fewer than RESERVE mappings can be taken between two counts.
INTERVAL = 1.0
_last = [float("-inf")]  # time.monotonic() of the last count

_MAPS = "/proc/self/maps"
_LIMIT = "/proc/sys/vm/max_map_count"
_RELEASERS = []  # jaxvs's own caches of compiled executables (their clear functions)


def register(clear) -> None:
    """Have :func:`release_programs` call ``clear()`` (a cache of compiled executables)."""
    _RELEASERS.append(clear)


def map_count() -> int | None:
    """The number of memory mappings of this process, or None where it cannot be read."""
    try:
        with open(_MAPS, "rb") as f:
            return sum(1 for _ in f)
    except OSError:
        return None


def map_limit() -> int | None:
    """``vm.max_map_count``, or None where it cannot be read."""
    try:
        with open(_LIMIT) as f:
            return int(f.read().split()[0])
    except (OSError, ValueError, IndexError):
        return None


def release_programs() -> None:
    """Drop every compiled program of this process: jaxvs's caches of executables and JAX's
    (``jax.clear_caches()``), then collect the garbage, so that their memory and memory
    mappings are returned. Results are unchanged: a program is compiled again when next
    used (from JAX's persistent compilation cache when one is set)."""
    for clear in _RELEASERS:
        clear()
    jax.clear_caches()
    gc.collect()


def ensure_room(reserve: int | None = None) -> bool:
    """Release every compiled program (:func:`release_programs`) when fewer than ``reserve``
    (default :data:`RESERVE`) memory mappings are left to this process; returns whether it
    did. Counts at most once per :data:`INTERVAL` seconds."""
    reserve = RESERVE if reserve is None else reserve
    now = time.monotonic()
    if now - _last[0] < INTERVAL:
        return False
    _last[0] = now
    limit = map_limit()
    count = map_count() if limit is not None else None
    if count is None or limit - count >= reserve:
        return False
    warnings.warn(f"jaxvs: this process holds {count} memory mappings of the "
                  f"{limit} Linux allows (vm.max_map_count); releasing every compiled "
                  f"program (they compile again when next used). Each compiled closed loop "
                  f"holds ~450; a process past the limit dies while compiling. Raise the "
                  f"limit (sysctl vm.max_map_count) or call jaxvs.release_programs() "
                  f"between studies to avoid recompiling.", RuntimeWarning, stacklevel=3)
    release_programs()
    return True
