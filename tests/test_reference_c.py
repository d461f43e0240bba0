"""The C loop of the benchmark (``benchmarks/reference_c.c``, driven by ``reference_c.py``)
against the NumPy reference (``benchmarks/reference_numpy.py``) and jaxvs: the final states,
the metrics of docs/model.md §8.4 and the status codes of §8.5, over short horizons.

The tests that run the C loop are skipped without gcc; the benchmark then skips its C rows
(the last test).
"""

import sys
from pathlib import Path

import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "benchmarks"))
import reference_c as rc  # noqa: E402
import reference_numpy as ref  # noqa: E402


DT = 1e-3
# A Monte Carlo of the plant: the paper's m2 and four others (per run), one lighter link 1.
M2 = 4.44 * np.array([1.0, 0.6, 0.8, 1.25, 1.6])
M1 = np.array([23.9, 23.9, 18.0, 23.9, 23.9])
# An obstacle 5.9 cm from the start: the fictitious force acts from the first step.
NEAR = dict(obstacle=(0.70, -0.55))


@pytest.fixture(scope="module")
def lib():
    if rc.available() is not None:
        pytest.skip(rc.available())
    return rc.build()


def numpy_run(n, x0, plant, transient=2.0, **params):
    """The NumPy reference's trajectory (n + 1, B, 19) and its metrics by the definitions of
    docs/model.md §8.4 (left-rectangle sums over the steps' start states; maxima and minima
    also over the final state), for runs that do not fail."""
    p0 = ref.paper_params()
    p = ref.paper_params(theta_hat0=p0["theta_hat0"], **plant, **params)  # the paper's prior
    traj = ref.trajectory_rk4(p, x0, DT, n)
    outs = [ref.outputs(traj[i], i * DT, p) for i in range(n + 1)]
    e2 = np.array([np.sum(o["e"] ** 2, axis=1) for o in outs])          # (n + 1, B)
    tau = np.array([o["tau"] for o in outs])                              # (n + 1, B, 2)
    dist = np.array([o["clearance"] for o in outs])
    t = DT * np.arange(n + 1)
    window = t >= transient
    m = dict(ise=DT * e2[:-1].sum(0), effort=DT * np.sum(tau[:-1] ** 2, axis=(0, 2)),
             zone_penalty=DT * np.sum(np.maximum(p["r_act"] - dist[:-1], 0.0) ** 2, axis=0),
             max_err=np.sqrt(e2[window].max(0)) if window.any() else np.full(len(x0), np.nan),
             min_clearance=dist.min(0), max_tau=np.abs(tau).max(axis=(0, 2)))
    theta = ref.theta_true(p)
    m["param_error"] = (np.linalg.norm(traj[-1].T[4:11] - theta, axis=0)
                        / np.linalg.norm(theta, axis=0))
    return traj, m


def rel(a, b):
    """max |a - b| / (1 + |b|), as benchmarks/bench.py measures the agreement of states."""
    a, b = np.asarray(a, np.float64), np.asarray(b, np.float64)
    return float(np.max(np.abs(a - b) / (1.0 + np.abs(b))))


def relm(a, b):
    """max |a - b| / |b| (0 only where both are 0): metrics, of any scale (zone_penalty is
    ~1e-5 m² s near the obstacle, 0 away from it)."""
    a, b = np.asarray(a, np.float64), np.asarray(b, np.float64)
    return float(np.max(np.abs(a - b) / np.maximum(np.abs(b), np.finfo(np.float64).tiny)))


@pytest.mark.parametrize("mode", ["refractory", "attractive", "off"])
def test_float64_matches_the_numpy_reference(lib, mode):
    """Same formulas in the same order, no contraction into fused multiply-adds: only the
    sin/cos polynomials (< 1 ulp) and sqrt for hypot differ, and the loop carries those
    roundings over 500 steps (observed <= 7e-14 in the state, <= 4e-14 in the metrics); 1e-10
    leaves margin and still catches a wrong term (dropping the leakage L theta_hat, 0.00025/s,
    moves the state by 1e-4)."""
    n, b = 500, len(M2)
    x0 = ref.initial_state(ref.paper_params(), b)
    plant = dict(m1=M1, m2=M2)
    traj, m = numpy_run(n, x0, plant, force_mode=mode, transient=0.2, **NEAR)
    out = rc.simulate(n, x0=x0, plant=plant, dtype="float64", lib=lib, force_mode=mode,
                      transient=0.2, **NEAR)
    assert out["final"].dtype == np.float64 and out["final"].shape == (b, 19)
    assert rel(out["final"], traj[-1]) <= 1e-10
    for k, v in m.items():
        assert relm(out["metrics"][k], v) <= 1e-10, k
    assert np.all(out["metrics"]["status"] == 0) and np.all(np.isinf(out["metrics"]["t_fail"]))
    if mode != "off":  # the force acted: the runs differ from the force-free loop
        assert np.all(m["zone_penalty"] > 0)


def test_float32_matches_the_float64_reference(lib):
    """float32 throughout (constants rounded once): its rounding (6e-8 relative) is amplified
    by the stiff start of the loop (670 N m at t = 0) to ~1e-5 over 500 steps (observed
    7e-6 in the state, <= 2.2e-5 in the metrics); 1e-4 is the benchmark's float32 tolerance."""
    n, b = 500, len(M2)
    x0 = ref.initial_state(ref.paper_params(), b)
    plant = dict(m2=M2)
    traj, m = numpy_run(n, x0, plant, transient=0.2, **NEAR)
    out = rc.simulate(n, x0=x0, plant=plant, dtype="float32", lib=lib, transient=0.2, **NEAR)
    assert out["final"].dtype == np.float32
    assert rel(out["final"], traj[-1]) <= 1e-4
    for k in ("ise", "effort", "zone_penalty", "max_err", "min_clearance", "max_tau"):
        assert relm(out["metrics"][k], m[k]) <= 1e-4, k


@pytest.mark.slow
def test_matches_jaxvs_metrics(lib):
    """Every field of jaxvs.Metrics of the paper run (float64, 0.3 s) and its final state
    (float64 is on in tests/conftest.py)."""
    import jaxvs

    r = jaxvs.simulate(jaxvs.paper_scenario(dtype="float64", duration=0.3), save_every=0)
    final = np.asarray(r.final.flat())
    out = rc.simulate(300, batch=1, lib=lib)
    assert rel(out["final"][0], final) <= 1e-10
    for k in rc.METRICS + ("param_error",):
        v, c = np.asarray(getattr(r.metrics, k)), out["metrics"][k][0]
        if k == "max_err":   # the window (t >= 2 s) is empty: NaN in both
            assert np.isnan(v) and np.isnan(c)
        elif k in ("status", "t_fail"):
            assert c == v, k
        else:
            assert relm(c, v) <= 1e-10, k


def test_failed_runs_are_frozen_and_flagged(lib):
    """docs/model.md §8.5, per run: run 1 has no link-2 inertia (H singular: NaN in the first
    step, NONFINITE at t = 0); run 2 (m2 = 4.0) exceeds a joint-speed limit of 6.361 rad/s
    (OVERSPEED) in the step the NumPy trajectory says, keeps the state at the start of that
    step, and its metrics cover the observations up to that start; runs 0 and 3 peak just
    below the limit (6.3603, 6.3544 rad/s) and are not disturbed by their neighbours. With
    min_det_rel above the start's 0.693, every run fails SINGULAR at t = 0."""
    n, limit = 300, 6.361
    x0 = ref.initial_state(ref.paper_params(), 4)
    plant = dict(m2=np.array([4.44, 0.0, 4.0, 5.5]), I2=np.array([0.24, 0.0, 0.24, 0.24]))
    out = rc.simulate(n, x0=x0, plant=plant, lib=lib, max_joint_speed=limit)
    st, tf = out["metrics"]["status"], out["metrics"]["t_fail"]
    assert st[1] == 1 and tf[1] == 0.0 and np.array_equal(out["final"][1], x0[1])
    assert out["metrics"]["ise"][1] > 0   # the observation at t = 0 counts
    for run in (0, 3):
        traj, m = numpy_run(n, x0[[run]], {k: v[[run]] for k, v in plant.items()})
        assert np.abs(traj[:, 0, 2:4]).max() < limit
        assert st[run] == 0 and np.isinf(tf[run])
        assert rel(out["final"][run], traj[-1, 0]) <= 1e-10
        assert relm(out["metrics"]["ise"][run], m["ise"]) <= 1e-10
    one = {k: v[[2]] for k, v in plant.items()}
    traj, _ = numpy_run(n, x0[[2]], one)
    speed = np.abs(traj[1:, 0, 2:4]).max(axis=1)
    i = int(np.argmax(speed > limit))          # the failing step: from t_i to t_i+1
    assert speed[i] > limit and 0 < i < n - 1
    assert st[2] == 2 and tf[2] == pytest.approx(i * DT, abs=1e-12)
    assert rel(out["final"][2], traj[i, 0]) <= 1e-10
    _, sums = numpy_run(i + 1, x0[[2]], one)   # left sums over t_0 .. t_i
    _, extremes = numpy_run(i, x0[[2]], one)   # extremes over t_0 .. t_i
    for k in ("ise", "effort", "zone_penalty"):
        assert relm(out["metrics"][k][2], sums[k]) <= 1e-10, k
    for k in ("min_clearance", "max_tau"):
        assert relm(out["metrics"][k][2], extremes[k]) <= 1e-10, k

    out = rc.simulate(n, x0=x0, plant=dict(m2=plant["m2"][[0, 2, 3, 0]]), lib=lib,
                      min_det_rel=0.8)
    assert np.all(out["metrics"]["status"] == 4) and np.all(out["metrics"]["t_fail"] == 0.0)
    assert np.array_equal(out["final"], x0)


def test_results_do_not_depend_on_tiles_or_threads(lib):
    """Each run is computed by the same operations in its vector lane, in the scalar
    remainder loop, in any tile and on any thread: bitwise the same results."""
    n, b = 50, 37
    plant = dict(m2=4.44 * np.linspace(0.5, 1.5, b))
    for dtype in ("float32", "float64"):
        base = rc.simulate(n, batch=b, plant=plant, dtype=dtype, lib=lib)
        for kw in (dict(tile=5), dict(tile=1), dict(threads=3), dict(tile=64, threads=2)):
            other = rc.simulate(n, batch=b, plant=plant, dtype=dtype, lib=lib, **kw)
            assert np.array_equal(other["final"], base["final"]), (dtype, kw)
            for k, v in base["metrics"].items():
                assert np.array_equal(other["metrics"][k], v, equal_nan=True), (dtype, kw, k)


def test_sin_cos_polynomials(lib):
    """The C loop's own sin/cos (a polynomial, so that the loop vectorises): absolute error
    below one ulp of 1 over |x| <= 1e4 rad, against long double sin/cos of the same values."""
    for dtype in (np.float64, np.float32):
        x = np.linspace(-1e4, 1e4, 400_001).astype(dtype)
        s, c = lib.sincos(x)
        xl = x.astype(np.longdouble)
        err = max(np.max(np.abs(s - np.sin(xl))), np.max(np.abs(c - np.cos(xl))))
        assert float(err) < np.finfo(dtype).eps, dtype


def test_bad_arguments_are_refused_before_the_c_call(lib):
    with pytest.raises(ValueError, match="dtype"):
        rc.simulate(10, batch=2, dtype="float16", lib=lib)
    with pytest.raises(ValueError, match="threads"):
        rc.simulate(10, batch=2, threads=0, lib=lib)
    with pytest.raises(ValueError, match="x0"):
        rc.simulate(10, x0=np.zeros((2, 18)), lib=lib)
    with pytest.raises(KeyError, match="plant"):
        rc.simulate(10, batch=2, plant={"m3": 1.0}, lib=lib)
    with pytest.raises(ValueError, match="force_mode"):
        rc.simulate(10, batch=2, force_mode="push", lib=lib)
    with pytest.raises(ValueError, match="lam"):
        rc.simulate(10, batch=2, lam=np.array([15.0, 15.0]), lib=lib)


def test_build_is_cached(lib):
    """One library per source, flags and compiler, in the git-ignored benchmarks/_build/."""
    assert rc.build() is lib and Path(lib.path).parent == rc.BUILD_DIR
    assert Path(lib.path).name.startswith("reference_c-") and lib.flags == rc.FLAGS


def test_without_a_compiler_the_benchmark_skips_its_c_rows(monkeypatch, capsys):
    """bench.py's C section without gcc: a "skipped" row, no failure, nothing compiled."""
    import bench

    monkeypatch.setattr(rc, "COMPILER", "no-such-c-compiler")
    assert rc.available() == "no C compiler (no-such-c-compiler not on PATH)"
    with pytest.raises(RuntimeError, match="no C compiler"):
        rc.build(force=True)
    res = bench.c_reference(quick=True, reps=1)
    assert res == dict(skipped=rc.available(), rows=[])
    assert "C reference (-O3 -march=native): skipped: no C compiler" in capsys.readouterr().out
