"""Compiled programs and the memory mappings they hold (``jaxvs._memory``): releasing them
returns the mappings, and a process near ``vm.max_map_count`` releases them itself, with a
warning, and computes the same numbers afterwards."""

import jax
import numpy as np
import pytest

import jaxvs
from jaxvs import _memory
from jaxvs.studies import programs as study_programs

linux = pytest.mark.skipif(_memory.map_count() is None or _memory.map_limit() is None,
                           reason="no /proc/self/maps or vm.max_map_count here")


def _scenario():
    return jaxvs.paper_scenario(duration=0.01)


@pytest.mark.slow
@linux
def test_release_programs_returns_the_mappings_of_a_compiled_loop():
    jaxvs.release_programs()
    before = _memory.map_count()
    jax.block_until_ready(jaxvs.simulate(_scenario(), save_every=0).final.q)
    compiled = _memory.map_count()
    jaxvs.release_programs()
    released = _memory.map_count()
    # one closed loop holds ~450 mappings (module docstring); 100 is well below that and
    # well above the few a Python object or a thread may add
    assert compiled - before > 100
    assert compiled - released > 100


@pytest.mark.slow
@linux
def test_near_the_limit_a_run_releases_the_programs_and_gives_the_same_numbers(monkeypatch):
    sc = _scenario()
    first = jaxvs.simulate(sc, save_every=0)
    study_programs._COMPILED[("a test's entry", 0)] = object()
    monkeypatch.setattr(_memory, "RESERVE", _memory.map_limit() + 1)  # always too few left
    monkeypatch.setattr(_memory, "INTERVAL", 0.0)  # count at every call
    with pytest.warns(RuntimeWarning, match="vm.max_map_count.*releasing every compiled"):
        again = jaxvs.simulate(sc, save_every=0)
    assert not study_programs._COMPILED  # the engine's executables were released too
    for a, b in zip(jax.tree_util.tree_leaves(first), jax.tree_util.tree_leaves(again)):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))


def test_without_proc_nothing_is_counted_or_released(monkeypatch):
    monkeypatch.setattr(_memory, "_MAPS", "/nonexistent/maps")
    monkeypatch.setattr(_memory, "_LIMIT", "/nonexistent/max_map_count")
    assert _memory.map_count() is None and _memory.map_limit() is None
    monkeypatch.setattr(_memory, "INTERVAL", 0.0)
    assert _memory.ensure_room(reserve=10**9) is False


def test_the_count_is_made_at_most_once_per_interval(monkeypatch):
    reads = []
    monkeypatch.setattr(_memory, "map_limit", lambda: reads.append(1) or 100)
    monkeypatch.setattr(_memory, "map_count", lambda: 0)
    monkeypatch.setattr(_memory, "INTERVAL", 3600.0)
    monkeypatch.setattr(_memory, "_last", [float("-inf")])
    assert [_memory.ensure_room(reserve=1) for _ in range(3)] == [False] * 3
    assert len(reads) == 1
