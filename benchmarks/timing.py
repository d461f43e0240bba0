"""Timing in turn, shared by ``bench.py`` and ``crossover.py``: on a shared machine whose
speed drifts by up to 2x over minutes, functions whose times are compared are called in
rounds, each calling every function once, so that a ratio compares calls made seconds
apart. No side effects on import (no JAX configuration)."""

from __future__ import annotations

import time

import jax


def round_robin(fns, *args, reps=3):
    """Time the compiled ``fns`` (a dict) in turn: ``reps`` rounds, each calling every
    function once (after one warm-up call each), so that all of them see the same machine,
    whose speed drifts by up to 2x over minutes when it is shared. Returns each function's
    best time, its last result and its time in each round (for ratios within a round)."""
    out = {k: jax.block_until_ready(f(*args)) for k, f in fns.items()}
    rounds = {k: [] for k in fns}
    for _ in range(reps):
        for k, f in fns.items():
            t0 = time.perf_counter()
            out[k] = jax.block_until_ready(f(*args))
            rounds[k].append(time.perf_counter() - t0)
    return {k: min(v) for k, v in rounds.items()}, out, rounds


def ratio_spread(rounds, base):
    """Each function's time over ``base``'s within each round: ``(min, max)`` per key."""
    return {k: (min(a / b for a, b in zip(v, rounds[base])),
                max(a / b for a, b in zip(v, rounds[base]))) for k, v in rounds.items()}


def span(lo_hi):
    """A ratio's ``(min, max)`` within the rounds (:func:`ratio_spread`) as the tables print
    it: ``"0.59-0.63"``."""
    return "{:.2f}-{:.2f}".format(*lo_hi)
