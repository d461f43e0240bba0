"""The benchmark command runs and its implementations agree (speed is not tested here).

The quick benchmark takes about a minute alone and several on a loaded machine: it is a
``slow`` test, and it has no wall-clock limit (a test checks results, not speed; a busy
machine made the 600 s limit it had fail a correct run)."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


@pytest.mark.slow
def test_quick_benchmark_runs_and_agrees(tmp_path):
    out = tmp_path / "quick.json"
    proc = subprocess.run([sys.executable, str(ROOT / "benchmarks" / "bench.py"), "--quick",
                           "--reps", "1", "--out", str(out)],
                          cwd=ROOT, capture_output=True, text=True)
    assert proc.returncode == 0, proc.stdout[-4000:] + proc.stderr[-4000:]
    res = json.loads(out.read_text())
    assert res["all_agree"] is True
    # jaxvs float64 against the NumPy batch version and against solve_ivp, before timing
    assert res["correctness"]["numpy_float64"]["max_rel_err"] <= 1e-8
    # RK4's own error at 1 ms over the stiff 0.1 s start-up is 1.85e-6 rad (fourth order:
    # 5.6e-9 at 0.25 ms); the quick check's tolerance is 1e-5 (bench.check_correctness).
    ivp = res["correctness"]["scipy_rk45_rtol1e-10"]
    assert ivp["max_abs_err_q_rad"] <= ivp["tol"] == 1e-5
    assert res["forward"] and all(r["batch_agrees_with_single_run"] for r in res["forward"])
    assert {r["dtype"] for r in res["numpy"]} == {"float32", "float64"}
    assert all(r["agree"] for r in res["numpy"] + res["scipy"])
    assert res["gradient"]["gradients_agree"] is True
    assert len(res["scaling"]) >= 2
    assert res["realistic"]["forward"] and all(r["finite"] for r in res["realistic"]["gradient"])
    assert res["three_link"] and all(r["finite"] and r["n_failed"] == 0 for r in res["three_link"])
    for r in res["forward"]:
        assert r["compile_s"] > 0 and r["run_steps_per_s"] > 0
    assert "Forward throughput" in proc.stdout and "NumPy batch baseline" in proc.stdout


def test_the_benchmark_test_has_no_time_limit():
    """The rule above, checked on this file: the quick benchmark's test is marked slow and
    its subprocess has no ``timeout`` (which a loaded machine could hit)."""
    import ast

    tree = ast.parse(Path(__file__).read_text())
    fn = next(n for n in tree.body if isinstance(n, ast.FunctionDef)
              and n.name == "test_quick_benchmark_runs_and_agrees")
    assert any(ast.unparse(d) == "pytest.mark.slow" for d in fn.decorator_list)
    calls = [n for n in ast.walk(fn) if isinstance(n, ast.Call)
             and ast.unparse(n.func) == "subprocess.run"]
    assert calls and all(k.arg != "timeout" for c in calls for k in c.keywords)


def test_the_suite_timer_counts_a_real_pytest_run(tmp_path):
    """``bench.py --suite``'s timer runs pytest in a fresh process and reads its counts from
    the summary line: checked on a real run of a three-test file (one fails)."""
    import runpy

    bench = runpy.run_path(str(ROOT / "benchmarks" / "bench.py"), run_name="bench")
    (tmp_path / "test_three.py").write_text(
        "def test_a():\n    pass\n\ndef test_b():\n    pass\n\ndef test_c():\n    assert 0\n")
    r = bench["suite_time"]([sys.executable, "-m", "pytest", "-q", "-p",
                             "no:cacheprovider", "test_three.py"], str(tmp_path))
    assert r["returncode"] == 1 and r["counts"] == {"passed": 2, "failed": 1}
    assert r["wall_s"] > 0 and "test_c" in r["tail"]
    assert r["command"] == "-m pytest -q -p no:cacheprovider test_three.py"
    assert bench["pytest_counts"]("790 passed, 3 warnings in 1463.21s (0:24:23)") == {
        "passed": 790, "warnings": 3}
    assert bench["pytest_counts"]("== 1 failed, 2 passed, 1 error in 0.5s ==") == {
        "failed": 1, "passed": 2, "errors": 1}
    assert bench["pytest_counts"]("no summary here") == {}


def test_the_arithmetic_counter_counts_each_instruction():
    """``benchmarks/hlo_ops.py`` counts the arithmetic instructions of an HLO module's text:
    two multiplies, an add and a sine here (and not the parameters or the tuple)."""
    import runpy

    ops = runpy.run_path(str(ROOT / "benchmarks" / "hlo_ops.py"), run_name="hlo_ops")
    text = """HloModule m
%fused (p0: f32[4]) -> f32[4] {
  %p0 = f32[4]{0} parameter(0)
  %a = f32[4]{0} multiply(f32[4]{0} %p0, f32[4]{0} %p0)
  %b = f32[4]{0} sine(f32[4]{0} %a)
  ROOT %c = f32[4]{0} add(f32[4]{0} %a, f32[4]{0} %b)
}
ENTRY %main (x: f32[4]) -> (f32[4]) {
  %x = f32[4]{0} parameter(0)
  %f = f32[4]{0} fusion(f32[4]{0} %x), kind=kLoop, calls=%fused
  %m = f32[4]{0} multiply(f32[4]{0} %f, f32[4]{0} %x)
  ROOT %t = (f32[4]{0}) tuple(f32[4]{0} %m)
}
"""
    assert ops["arithmetic"](text) == 4
    import jax
    import jax.numpy as jnp
    compiled = jax.jit(lambda x: jnp.sin(x * x) + x).lower(jnp.ones(4)).compile().as_text()
    assert ops["arithmetic"](compiled) >= 3


def test_the_arithmetic_counter_splits_a_checkpointed_gradient_by_part():
    """``hlo_ops.by_phase`` splits the arithmetic of a real compiled gradient with
    ``simulate``'s checkpointing in miniature (a scan over checkpointed segments, each a scan
    of rematerialised steps) into the parts of the reverse pass: each part has instructions,
    and the parts add up to the whole count."""
    import runpy

    import jax
    import jax.numpy as jnp
    from jax import lax

    ops = runpy.run_path(str(ROOT / "benchmarks" / "hlo_ops.py"), run_name="hlo_ops")
    step = jax.checkpoint(lambda x, _: (jnp.sin(x) * x, None), prevent_cse=False)
    segment = jax.checkpoint(lambda x, _: (lax.scan(step, x, None, length=5)[0], None))
    f = lambda x: jnp.sum(lax.scan(segment, x, None, length=4)[0])  # noqa: E731
    text = jax.jit(jax.grad(f)).lower(jnp.ones(4)).compile().as_text()
    parts = ops["by_phase"](text)
    assert sum(parts.values()) == ops["arithmetic"](text)
    for part in ("forward pass", "segment recomputed", "step rematerialised",
                 "transposed step"):
        assert parts.get(part, 0) > 0, (part, parts)
    assert ops["phase"]("jit(f)/mul") == "forward pass"


@pytest.mark.parametrize("argv", [["--steps", "0"], ["--checkpoint-every", "-1"]])
def test_the_arithmetic_counter_refuses_bad_options(argv, capsys):
    """``hlo_ops.py`` names a bad option and its range before anything compiles."""
    import runpy

    ops = runpy.run_path(str(ROOT / "benchmarks" / "hlo_ops.py"), run_name="hlo_ops")
    with pytest.raises(SystemExit) as e:
        ops["main"](argv)
    assert e.value.code == 2 and f"{argv[0]} must be an integer >= 1" in capsys.readouterr().err


def test_the_gradient_modes_are_timed_in_turn():
    """``bench.round_robin`` calls every function once per round, in turn, and keeps each
    one's best time; ``ratio_spread`` gives the ratio to the base within each round (``span``
    prints it). Checked with functions that record the order of their calls and stated
    times."""
    import runpy

    bench = runpy.run_path(str(ROOT / "benchmarks" / "bench.py"), run_name="bench")
    calls = []

    def f(name):
        return lambda x: calls.append(name) or x + len(calls)

    best, last, rounds = bench["round_robin"]({"a": f("a"), "b": f("b")}, 0, reps=3)
    assert calls == ["a", "b"] * 4  # one warm-up call each, then 3 rounds in turn
    assert last == {"a": 7, "b": 8} and set(best) == {"a", "b"}
    assert all(len(v) == 3 and min(v) == best[k] for k, v in rounds.items())
    spread = bench["ratio_spread"]({"f": [1.0, 2.0, 4.0], "g": [3.0, 4.0, 4.0]}, "f")
    assert spread == {"f": (1.0, 1.0), "g": (1.0, 3.0)}
    assert bench["span"](spread["g"]) == "1.00-3.00"  # as both gradient tables print it


@pytest.mark.parametrize("argv, what", [(["--batches", "4,0"], "--batches"),
                                        (["--batches", "x"], "--batches"),
                                        (["--steps", "0"], "--steps"),
                                        (["--rounds", "-1"], "--rounds")])
def test_the_crossover_script_refuses_bad_options(argv, what, capsys):
    """``crossover.py`` names a bad option and its range before anything compiles."""
    import runpy

    cross = runpy.run_path(str(ROOT / "benchmarks" / "crossover.py"), run_name="crossover")
    with pytest.raises(SystemExit) as e:
        cross["main"](argv)
    err = capsys.readouterr().err
    assert e.value.code == 2 and what in err and ">= 1" in err


def test_the_compile_log_counts_a_program_compiled_again(tmp_path, capsys):
    """benchmarks/compile_log.py as a plugin of a real pytest run: two tests compile one
    program (the caches cleared between them), a third another; the summary sees three
    compilations of two programs, one of them again in the same process."""
    import runpy

    (tmp_path / "test_two.py").write_text(
        "import jax, jax.numpy as jnp\n"
        "def f(x):\n    return jnp.sin(x) * 2\n"
        "def test_a():\n    jax.jit(f)(jnp.ones(3)).block_until_ready()\n"
        "def test_b():\n    jax.clear_caches(); jax.jit(f)(jnp.ones(3)).block_until_ready()\n"
        "def test_c():\n    jax.jit(f)(jnp.ones(5)).block_until_ready()\n")
    logs = tmp_path / "logs"
    env = {k: v for k, v in os.environ.items() if k != "JAX_COMPILATION_CACHE_DIR"}
    env = {**env, "JAXVS_COMPILE_LOG": str(logs),
           "PYTHONPATH": os.pathsep.join([str(ROOT / "benchmarks"),
                                          os.environ.get("PYTHONPATH", "")])}
    proc = subprocess.run([sys.executable, "-m", "pytest", "-p", "compile_log", "-q", "-n", "0",
                           "-p", "no:cacheprovider", "-c", os.devnull,
                           str(tmp_path / "test_two.py")],
                          cwd=tmp_path, env=env, capture_output=True, text=True)
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    log = runpy.run_path(str(ROOT / "benchmarks" / "compile_log.py"), run_name="compile_log")
    rows = [r for r in log["read"](logs) if r["name"] == "jit_f"]
    assert [r["test"].split("::")[1] for r in rows] == ["test_a", "test_b", "test_c"]
    assert rows[0]["key"] == rows[1]["key"] != rows[2]["key"]
    s = log["summary"](rows)
    assert (s["compiles"], s["programs"], s["workers"]) == (3, 2, 1)
    assert s["again_s"] == s["again_same_worker_s"] == rows[1]["s"] > 0
    assert log["main"]([str(logs)]) == 0
    assert "compiling a program again" in capsys.readouterr().out
    assert log["main"]([str(tmp_path)]) == 1
    assert "no compilations logged" in capsys.readouterr().err
