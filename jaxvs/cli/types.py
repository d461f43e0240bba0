"""The argparse types of the scripts (``sweeps/``) and the ``jaxvs`` command: each checks a
value while the options are parsed, before anything else runs, and names the valid range
(``SCRIPT: error: argument --OPT: ...``, exit 2; docs/bad_inputs.md)."""

from __future__ import annotations

import argparse
import math

from .._checks import CHUNK_MAX, RUNS_MAX, SEED_MAX  # the bounds of --chunk, --runs, --seed


def integer(lo=None, hi=None, allowed=(), *, cap=None, why=None):
    """An argparse type: an integer in ``[lo, hi]`` (or one of ``allowed``); ``cap``: an upper
    bound named only for a value above it, with the reason ``why`` (``must be an integer in
    [lo, cap] (why)``), so that the message below ``lo`` stays ``>= lo``."""
    def parse(text):
        try:
            v = int(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"must be an integer, got {text!r}") from None
        if v in allowed:
            return v
        if cap is not None and v > cap:
            because = f" ({why})" if why else ""
            raise argparse.ArgumentTypeError(f"must be an integer in [{lo}, {cap}]{because}, "
                                             f"got {text!r}")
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


def integers(text):
    """An argparse type: comma-separated integers (``""``: none)."""
    try:
        return [int(x) for x in text.split(",") if x.strip()]
    except ValueError:
        raise argparse.ArgumentTypeError(f"must be comma-separated integers, got "
                                         f"{text!r}") from None


def numbers(positive=False):
    """An argparse type: comma-separated numbers, at least one, all finite (and > 0 with
    ``positive``)."""
    def parse(text):
        try:
            v = [float(x) for x in text.split(",") if x.strip()]
        except ValueError:
            raise argparse.ArgumentTypeError(f"must be comma-separated numbers, got "
                                             f"{text!r}") from None
        if not v or not all(math.isfinite(x) and (x > 0 or not positive) for x in v):
            raise argparse.ArgumentTypeError(
                f"must be {'positive ' if positive else ''}finite numbers, got {text!r}")
        return v
    parse.__name__ = "numbers"
    return parse


def names(allowed):
    """An argparse type: comma-separated distinct names of ``allowed``, returned in the
    order of ``allowed``."""
    def parse(text):
        got = [x.strip() for x in text.split(",") if x.strip()]
        bad = [x for x in got if x not in allowed]
        if not got or bad or len(set(got)) != len(got):
            raise argparse.ArgumentTypeError(
                f"must be a comma-separated list of distinct names from {', '.join(allowed)}, "
                f"got {text!r}")
        return tuple(x for x in allowed if x in got)
    parse.__name__ = "names"
    return parse


positive = number(0, strict=True)
nonnegative = number(0)
seed = integer(0, SEED_MAX)


def runs(lo=1, cap=RUNS_MAX):
    """An argparse type for a study's number of runs: an integer in ``[lo, cap]``
    (:data:`jaxvs._checks.RUNS_MAX`: run indices stay int32 and the metrics of every run fit
    in memory)."""
    return integer(lo, cap=cap, why="runs of one study: their metrics are kept in memory, "
                                    "72 bytes a run")


def chunk_size(lo=1):
    """An argparse type for runs simulated at once (a chunk, a tuning batch): an integer in
    ``[lo, CHUNK_MAX]`` (:data:`jaxvs._checks.CHUNK_MAX`)."""
    return integer(lo, cap=CHUNK_MAX, why="runs simulated at once")
