"""Tests run with float64 available (jax_enable_x64); float32 runs cast explicitly.

The suite runs on every core (pytest-xdist: ``-n auto`` in ``pyproject.toml``). The scripts
and commands that tests start as subprocesses share one JAX compilation cache for the
session (a temporary folder, removed at the end), so that a program that several of them
compile is compiled once. A ``JAX_COMPILATION_CACHE_DIR`` set by the user is used instead
and kept.

The test processes themselves (the xdist workers) write no cache: twice, late in a full run,
a worker died of a segmentation fault inside jaxlib 0.10.2's ``executable.serialize()``
while writing a program into the cache (a theory sweep once, a checkpointed tuning gradient
once); each test passed alone, also with every program written to the cache, so the crash
was not reproduced. A short-lived subprocess never showed it. (Both were late in long-lived
workers; the mapping limit below may explain them, not checked.) One full run with the
workers writing the shared cache too (2026-12-24, other jobs beside it) took about 27 min
against 28–29 min without: no gain told apart from the load, so they still write none.

A worker also releases its compiled programs after each test module
(:func:`_release_programs`): each compiled closed loop holds about 450 memory mappings of
the process (its machine code), and a worker that kept every program of half the suite held
33 000 of them, half of Linux's default ``vm.max_map_count`` (65 530). A process brought to
100 mappings below that limit (small anonymous mappings) and then compiling one closed loop
printed ``LLVM compilation error: Cannot allocate memory`` and died of a segmentation fault;
with 5 000 left it compiled and ran."""

import gc
import os
import shutil
import sys
import tempfile

_OWN_CACHE = "JAX_COMPILATION_CACHE_DIR" not in os.environ
if _OWN_CACHE:  # set before the workers start, which inherit it
    os.environ["JAX_COMPILATION_CACHE_DIR"] = tempfile.mkdtemp(prefix="jaxvs-tests-jit-")

# a command run inside a test process (``main([...])``) leaves the cache to JAX's setting
# (none here, the subprocesses' folder there) instead of turning on ~/.cache/jaxvs/jit
os.environ.setdefault("JAXVS_COMPILATION_CACHE", "0")

import jax  # noqa: E402
import pytest  # noqa: E402

jax.config.update("jax_enable_x64", True)
# the subprocesses read JAX_COMPILATION_CACHE_DIR; this process uses no persistent cache
jax.config.update("jax_compilation_cache_dir", None)


@pytest.fixture(autouse=True, scope="module")
def _release_programs():
    """After a test module: drop every compiled program (:func:`jaxvs.release_programs`:
    JAX's caches and the study engine's executables), so that a worker's memory mappings
    stay bounded (module docstring)."""
    yield
    memory = sys.modules.get("jaxvs._memory")
    if memory is not None:
        memory.release_programs()


def pytest_sessionfinish(session):
    """A worker collects the garbage of its session now, before it reports that it has
    finished, and freezes what survives, so that it ends within the 5 s that execnet gives a
    finished worker before interrupting it (SIGINT). Without this, pytest's last collection,
    made after that report over the heap of a worker that ran half the suite (its JAX
    programs' objects; 0.7 s after 9 tests), ran past the 5 s, and the interrupt, raised in
    jax's gc callback (``_xla_gc_callback``), ended a green suite with a
    ``PytestUnraisableExceptionWarning`` and a ``KeyboardInterrupt`` traceback."""
    if hasattr(session.config, "workerinput"):
        gc.collect()
        gc.freeze()


def pytest_unconfigure(config):
    if _OWN_CACHE and not hasattr(config, "workerinput"):  # the controller, at the very end
        shutil.rmtree(os.environ["JAX_COMPILATION_CACHE_DIR"], ignore_errors=True)
