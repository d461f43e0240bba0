"""JAX's persistent compilation cache for the command line (jaxvs.cli.cache): on by default,
so that the second run of the same command compiles nothing; off with --no-compile-cache or
JAXVS_COMPILATION_CACHE=0. The runs are real subprocesses (a cache is per process)."""

import os
import subprocess
import sys

import pytest

pytestmark = pytest.mark.slow


def _run(tmp_path, out, *extra, cache=None):
    env = {k: v for k, v in os.environ.items() if k != "JAX_COMPILATION_CACHE_DIR"}
    if cache is not None:
        env["JAXVS_COMPILATION_CACHE"] = str(cache)
    cmd = [sys.executable, "-m", "jaxvs", "paper", "--duration", "0.05", "--save-every", "5",
           "--out", str(tmp_path / out), *extra]
    r = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, r.stderr
    return r


def _entries(folder):
    return sorted(p.name for p in folder.iterdir()) if folder.exists() else []


def test_second_run_compiles_nothing_and_the_cache_can_be_turned_off(tmp_path):
    cache = tmp_path / "jit"
    _run(tmp_path, "a", cache=cache)
    first = _entries(cache)
    assert first, "the first run wrote no program into the cache"
    _run(tmp_path, "b", cache=cache)
    assert _entries(cache) == first  # every program came from the cache
    other = tmp_path / "jit2"
    _run(tmp_path, "c", "--no-compile-cache", cache=other)
    _run(tmp_path, "d", cache="0")
    assert _entries(other) == []
    assert not (tmp_path / "0").exists()


def test_default_folder_is_jaxvs_own(monkeypatch, tmp_path):
    from jaxvs.cli import cache

    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path))
    assert cache.default_dir() == str(tmp_path / "jaxvs" / "jit")
