"""Tests run with float64 available (jax_enable_x64); float32 runs cast explicitly.

The suite runs on every core (pytest-xdist: ``-n auto`` in ``pyproject.toml``). Its
processes, the workers and the scripts that tests start, share one JAX compilation cache for
the session (a temporary folder, removed at the end), so that a program that several tests
compile is compiled once. A ``JAX_COMPILATION_CACHE_DIR`` set by the user is used instead
and kept."""

import gc
import os
import shutil
import tempfile

_OWN_CACHE = "JAX_COMPILATION_CACHE_DIR" not in os.environ
if _OWN_CACHE:  # set before the workers start, which inherit it
    os.environ["JAX_COMPILATION_CACHE_DIR"] = tempfile.mkdtemp(prefix="jaxvs-tests-jit-")

import jax  # noqa: E402

jax.config.update("jax_enable_x64", True)
jax.config.update("jax_compilation_cache_dir", os.environ["JAX_COMPILATION_CACHE_DIR"])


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
