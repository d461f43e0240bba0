"""Sensitivity analyses (jaxvs.analysis.sensitivity) and space-filling designs
(jaxvs.studies.uncertainty): Sobol' indices of a function with known indices, designs independent of
the chunking, exact per-run derivatives against central differences, the script.

The gradient check and the script share one compiled forward program and one compiled
Jacobian program (float64, 0.3 s runs, the default model, chunks of 4), so the file runs in
well under a minute.
"""

import dataclasses
import json

import jax
import numpy as np
import pytest
from helpers import run_script

import jaxvs
from jaxvs import studies
from jaxvs.sim.batch import concat, take
from jaxvs.analysis import sensitivity as sens
from jaxvs.studies.uncertainty import (Fixed, LogNormal, Normal, UncertaintyError, UncertaintyModel,
                               Uniform, get_field, set_field)

DURATION = 0.3   # s: short runs (float64) for the derivative check and the script
TRANSIENT = 0.1  # s: so that max_err has a window
CHUNK = 4


def ishigami(u):
    """Ishigami (a = 7, b = 0.1) on [-pi, pi]^3, from points of the unit cube (3, n)."""
    x = -np.pi + 2 * np.pi * np.asarray(u)
    return np.sin(x[0]) + 7 * np.sin(x[1]) ** 2 + 0.1 * x[2] ** 4 * np.sin(x[0])


def test_ishigami_indices_match_the_analytic_values_within_the_intervals():
    r = sens.sobol_indices(ishigami, 3, 2**11, seed=0, outputs=["f"], inputs=["x1", "x2", "x3"])
    s1 = np.array([0.314, 0.442, 0.0])
    st = np.array([0.558, 0.442, 0.244])
    assert np.all((r.first_low[0] <= s1) & (s1 <= r.first_high[0])), (r.first_low, r.first_high)
    assert np.all((r.total_low[0] <= st) & (st <= r.total_high[0])), (r.total_low, r.total_high)
    np.testing.assert_allclose(r.first_order[0], s1, atol=0.03)
    np.testing.assert_allclose(r.total_order[0], st, atol=0.03)
    assert r.n_evaluations == 2**11 * 5 and r.ranking("f") == ["x1", "x2", "x3"]
    # Reproducible by seed (design and bootstrap), without touching NumPy's global state.
    state = np.random.get_state()[1].copy()
    again = sens.sobol_indices(ishigami, 3, 2**11, seed=0)
    np.testing.assert_array_equal(again.first_low, r.first_low)
    np.testing.assert_array_equal(np.random.get_state()[1], state)
    with pytest.raises(jaxvs.StudyError, match="power of two"):
        sens.sobol_indices(ishigami, 3, 1000)


def design_model(design, n, **kw):
    return UncertaintyModel({"plant.m1": Uniform(20), "plant.payload": Uniform(low=0, high=1),
                             "q0": Normal(np.radians(3.0)), "camera.scale": LogNormal(0.05),
                             "path.omega": Fixed(1.2)}, design=design, n_design=n, **kw)


FIELDS = ("plant.m1", "plant.payload", "q0", "camera.scale", "path.omega")


@pytest.mark.slow
@pytest.mark.parametrize("design", ["lhs", "sobol"])
def test_designs_do_not_depend_on_the_chunking(design):
    base, n = jaxvs.paper_scenario(duration=DURATION), 40
    m = design_model(design, n)
    whole = m.sample(base, 5, np.arange(n))
    for chunk in (1, 7, 16):
        parts = [m.sample(base, jax.random.PRNGKey(5), np.arange(i, min(i + chunk, n)))
                 for i in range(0, n, chunk)]
        for name in FIELDS:
            np.testing.assert_array_equal(np.concatenate([get_field(p, name) for p in parts]),
                                          get_field(whole, name), err_msg=f"{name}, {chunk}")
    # Run i is row i of the design, mapped through each distribution.
    u = m.design_points(5)
    assert u.shape == (n, 5) and m.dimension_labels() == [
        "camera.scale", "plant.m1", "plant.payload", "q0[0]", "q0[1]"]
    from scipy.special import ndtri
    np.testing.assert_allclose(whole.plant.m1, 23.9 * (1 + 0.2 * (2 * u[:, 1] - 1)))
    np.testing.assert_allclose(whole.q0, np.radians([30.0, 45.0])
                               + np.radians(3.0) * ndtri(u[:, 3:5]))
    np.testing.assert_allclose(whole.camera.scale, 72727 * np.exp(0.05 * ndtri(u[:, 0])),
                               rtol=1e-12)
    assert np.all(whole.path.omega == 1.2)
    if design == "lhs":  # one point in each of the n strata of every dimension
        for j in range(5):
            assert sorted(np.floor(u[:, j] * n).astype(int)) == list(range(n))
    assert not np.array_equal(m.design_points(6), u)
    # Starts outside the zone: redrawn runs still do not depend on the chunking.
    dm = dataclasses.replace(studies.default_model(), design=design, n_design=n)
    a = dm.sample(base, 1, np.arange(n))
    b = concat(*(dm.sample(base, 1, np.arange(i, min(i + 9, n))) for i in range(0, n, 9)))
    np.testing.assert_array_equal(a.q0, b.q0)
    from jaxvs.model.workspace import start_clearance
    assert np.all(start_clearance(a) >= 0.1 + studies.START_MARGIN - 1e-12)


def test_unit_points_with_a_key_keep_starts_outside_the_zone_deterministically():
    """The Sobol' study's start conditioning: a function of each point, not of its place."""
    from jaxvs.model.workspace import start_clearance

    base, dm = jaxvs.paper_scenario(), studies.default_model()
    u = np.random.default_rng(0).random((200, len(dm.dimensions())))
    free = dm.from_unit(base, u)
    a = dm.from_unit(base, u, key=3)
    b = dm.from_unit(base, u[::-1], key=3)
    np.testing.assert_array_equal(a.q0, b.q0[::-1])
    limit = 0.1 + studies.START_MARGIN
    near = start_clearance(free) < limit
    assert near.any() and np.all(start_clearance(a) >= limit - 1e-12)
    np.testing.assert_array_equal(a.q0[~near], free.q0[~near])  # the others run as drawn
    np.testing.assert_array_equal(a.plant.m1, free.plant.m1)


def test_design_options_are_checked_and_random_is_unchanged():
    with pytest.raises(UncertaintyError, match="n_design"):
        design_model("sobol", None)
    with pytest.raises(UncertaintyError, match="design must be one of"):
        design_model("halton", 8)
    with pytest.raises(UncertaintyError, match="n_design is for"):
        design_model("random", 8)
    with pytest.raises(UncertaintyError, match="outside the design"):
        design_model("lhs", 8).sample(jaxvs.paper_scenario(), 0, np.arange(9))
    base = jaxvs.paper_scenario()
    r = design_model("random", None)
    plain = UncertaintyModel(r.dists)
    assert r.describe() == plain.describe() and "design" not in plain.describe()
    np.testing.assert_array_equal(r.sample(base, 3, np.arange(5)).q0,
                                  plain.sample(base, 3, np.arange(5)).q0)
    assert design_model("sobol", 8).describe()["design"]["kind"] == "sobol"


def test_importance_masks_failed_runs_and_nan_derivatives():
    jac = np.ones((4, 1, 2))
    jac[1] = 1e9     # a failed run: huge derivatives, masked by its status
    jac[2, 0, 0] = np.nan  # a non-finite derivative: this run is dropped for the metric
    loc = sens.LocalSensitivities(inputs=["a", "b"], metrics=["ise"],
                                  x=np.array([[0.0, 0.0], [1, 2], [2, 4], [3, 6.0]]),
                                  values=np.ones((4, 1)), jac=jac,
                                  status=np.array([0, 2, 0, 0]), design="random", seed=0,
                                  timings={})
    np.testing.assert_allclose(loc.importance(), [np.std(loc.x, 0)])
    r = loc.ranking()["ise"]
    assert r["runs_used"] == 2 and [q["quantity"] for q in r["ranking"]] == ["b", "a"]


def fd_base():
    return jaxvs.paper_scenario(duration=DURATION, dtype="float64", transient=TRANSIENT)


@pytest.fixture(scope="module")
def local():
    return sens.local_sensitivities(fd_base(), studies.default_model(), 3, seed=0, chunk=CHUNK,
                                    progress=False)


@pytest.mark.slow
def test_gradients_match_central_differences(local):
    """jacfwd through simulate against central differences of the same float64 runs.

    Step h_j = 1e-5 max(|x_j|, 0.1) (relative; the floor keeps offsets near zero from
    getting a vanishing step). Errors of the central difference: truncation O((h/x)^2)
    relative ~ 1e-10, and the rounding noise of a metric over a 300-step run (about 1e-13
    |f| observed, from cancellations in the loop) divided by h, ~ 1e-8 |f| / |x| (at
    h = 1e-6 this noise was already 1e-5 relative on max_tau). The max-type metrics
    (max_err, max_tau, min_clearance) are piecewise smooth; the step does not move their
    arg-max step on these runs. Observed: at most 5e-6 relative and 9e-8 |f| / |x|.
    Tolerance: |J - FD| <= 1e-4 |FD| + 1e-6 |f| / max(|x_j|, 0.1), ten times the worst
    observed error and far below a real mismatch (a missing term is O(1)). zone_penalty is 0
    on these runs (no zone entry in 0.3 s), so only its zero derivative is checked.
    """
    base, model = fd_base(), studies.default_model()
    assert np.all(local.healthy)
    x, n, d = local.x, *local.x.shape
    h = 1e-5 * np.maximum(np.abs(x), 0.1)
    spec = sens._spec(model)
    batch = studies.MonteCarlo(base, model, 0).build(np.arange(n))
    runs = []
    for sign in (1, -1):
        for j in range(d):
            xp = x.copy()
            xp[:, j] += sign * h[:, j]
            b = batch
            for name, shape in spec:  # the quantities as jacfwd sees them
                cols = [k for k, lab in enumerate(model.dimensions()) if lab[0] == name]
                b = set_field(b, name, xp[:, cols].reshape(n, *shape))
            runs.append(b)
    pert = concat(*runs)
    res = studies.run_study(lambda idx: take(pert, np.asarray(idx)), 2 * d * n, chunk=CHUNK,
                            progress=False)
    assert np.all(res.metrics["status"] == 0)
    for i, name in enumerate(local.metrics):
        f = np.asarray(res.metrics[name]).reshape(2, d, n)
        fd = (f[0] - f[1]).T / (2 * h)                      # (n, d)
        jac = local.jac[:, i, :]
        tol = 1e-4 * np.abs(fd) + 1e-6 * np.abs(local.values[:, i:i + 1]) / np.maximum(
            np.abs(x), 0.1)
        bad = np.abs(jac - fd) > tol
        assert not bad.any(), (name, np.argwhere(bad)[:5], jac[bad][:5], fd[bad][:5])
    # The metric values of the Jacobian runs are the study's values of the same runs.
    ref = studies.run_study(lambda idx: take(batch, np.asarray(idx)), n, chunk=CHUNK,
                            progress=False).metrics
    for i, name in enumerate(local.metrics):
        np.testing.assert_allclose(local.values[:, i], ref[name], rtol=1e-12, err_msg=name)


@pytest.mark.slow
def test_sobol_keeps_healthy_values_and_puts_failed_runs_at_the_worst_end(monkeypatch):
    """The estimator sees every healthy value as it is, also outside the range of matrix A's
    healthy runs (before, every value was clipped to that range, also where no run failed);
    a failed run, or a non-finite value, takes the worst end of the range."""
    seen = []
    real = sens.sobol_indices

    def spy(func, *args, **kwargs):
        def recorded(u):
            y = func(u)
            seen.append(np.array(y))
            return y
        return real(recorded, *args, **kwargs)

    monkeypatch.setattr(sens, "sobol_indices", spy)
    model = UncertaintyModel({"plant.m1": Uniform(20), "plant.payload": Uniform(low=0, high=1)})
    sob = sens.sobol_study(fd_base(), model, 4, seed=0, metrics=("ise", "min_clearance"),
                           chunk=CHUNK, n_resamples=20, progress=False)
    met = sob.samples[2]
    assert np.all(met["status"] == 0) and [c["failed"] for c in sob.calls] == [0, 0, 0]
    np.testing.assert_array_equal(seen[0][0], met["ise"][:4])  # A
    np.testing.assert_array_equal(seen[1][0], met["ise"][4:])  # B, as run
    np.testing.assert_array_equal(seen[1][1], met["min_clearance"][4:])
    lo, hi = sob.bounds["ise"]
    later = np.concatenate([seen[1][0], seen[2][0]])  # B and AB
    assert np.any((later < lo) | (later > hi))  # values outside A's range, not clipped
    assert sob.outside["ise"] == np.sum((later < lo) | (later > hi)) and sob.censored["ise"] == 0
    y, n_out, n_cens = sens.censor(np.array([1.0, 5.0, np.nan, 2.0]),
                                   np.array([False, False, False, True]), "ise", [1.5, 3.0])
    np.testing.assert_array_equal(y, [1.0, 5.0, 3.0, 3.0])
    assert (n_out, n_cens) == (2, 0)
    y, _, _ = sens.censor(np.array([0.5, 0.4]), np.array([False, True]), "min_clearance",
                          [0.3, 0.6])
    np.testing.assert_array_equal(y, [0.5, 0.3])  # the lowest clearance is the worst
    y, _, n_cens = sens.censor(np.array([0.0, 4.0]), np.array([False, False]), "log_ise",
                               [2.0, 3.0])
    np.testing.assert_allclose(y, np.log([2.0, 4.0]))
    assert n_cens == 1


@pytest.mark.slow
def test_script_writes_summary_with_sobol_and_gradient_ranking(tmp_path, local, capsys):
    out = tmp_path / "sens"
    # In-process and with the gradient check's settings: the compiled programs are shared.
    rc = run_script("sensitivity", ["--out", out, "--runs", "2", "--duration", str(DURATION),
                      "--dtype", "float64", "--seed", "0", "--preset", "paper",
                      "--chunk", str(CHUNK), "--jac-chunk", str(CHUNK), "--no-progress",
                      "--host-devices", "1", "--resamples", "50", "--design", "lhs"])
    assert rc == 0
    s = json.loads((out / "summary.json").read_text())
    labels = studies.default_model().dimension_labels()
    sob = s["sobol"]["paper"]
    assert sob["n"] == 2 and sob["evaluations"] == 2 * (len(labels) + 2)
    assert set(sob["indices"]) >= {"ise", "min_clearance", "failed", "log_ise"}
    assert "max_err" in sob["dropped_metrics"]  # 0.3 s runs end before the 2 s transient
    assert sob["starts_conditioned"] and set(sob["healthy_range_of_A"]) >= {"ise", "min_clearance"}
    assert set(sob["indices"]["ise"]) == set(labels)
    assert {"S1", "S1_ci", "ST", "ST_ci"} == set(sob["indices"]["ise"]["q0[0]"])
    g = s["gradient_ranking"]["paper"]["metrics"]["ise"]["ranking"]
    assert sorted(r["quantity"] for r in g) == sorted(labels)
    assert s["seed"] == 0 and s["version"] == jaxvs.__version__ and "run_info" in s
    assert s["config"]["runs"] == 2 and "rank_agreement" in s and "failure_drivers" in s
    assert "log_ise" in s["gradient_ranking"]["paper"]["metrics"]
    assert "log_ise" in s["rank_agreement"]["paper"]
    assert (out / "sensitivity_paper.png").stat().st_size > 0
    assert (out / "gradient_paper.png").stat().st_size > 0
    with np.load(out / "samples_paper.npz") as z:
        assert z["grad_jac"].shape == (2, len(sens.GRADIENT_METRICS), len(labels))
        assert z["sobol_x"].shape == (4, len(labels))


@pytest.mark.parametrize("argv, msg", [
    (["--runs", "3"], "power of two"),
    (["--duration", "-1"], "--duration"),
    (["--realistic-filter", "1"], "B0,B1"),
    (["--confidence", "1.5"], "--confidence"),
])
def test_script_checks_options_before_simulating(tmp_path, capsys, argv, msg):
    assert run_script("sensitivity", ["--out", tmp_path / "o", *argv]) == 2
    assert msg in capsys.readouterr().err


def test_script_refuses_a_file_as_output_folder(tmp_path, capsys):
    f = tmp_path / "file"
    f.write_text("")
    assert run_script("sensitivity", ["--out", f]) == 2
    assert "exists and is not a folder" in capsys.readouterr().err


def test_presets_build_the_paper_and_the_realistic_loop_under_an_update_form():
    from jaxvs.analysis import sensitivity_study as study

    base, model, text = study.preset("paper", duration=0.3)
    assert base.control_period == 0 and "plant.friction_viscous" not in model.dists
    assert text == "jaxvs.paper_scenario() under jaxvs.studies.default_model()"
    base, model, text = study.preset("realistic", duration=0.3, control_update="euler",
                                     filter=(2500.0, 100.0))
    want = jaxvs.realistic_scenario(duration=0.3, control_update="euler",
                                    gains=jaxvs.Gains(b0=2500.0, b1=100.0))
    assert jaxvs.sim.scenario.scenario_to_dict(base) == \
        jaxvs.sim.scenario.scenario_to_dict(want)
    assert model.dists["plant.friction_coulomb"].percent == study.FRICTION_PERCENT
    assert "control_update=euler" in text
    with pytest.raises(jaxvs.ScenarioError, match=r"--duration/--dt \(realistic preset\): "
                                                  r"control_period=0.001 s"):
        study.preset("realistic", dt=4e-4)
    wall, _, text = study.preset("realistic", task=jaxvs.wall_scenario, duration=0.3)
    assert type(wall.obstacle).KIND == "wall" and wall.hardware and "wall_scenario" in text


@pytest.mark.slow
def test_script_analyses_the_realistic_preset_under_an_update_form(tmp_path):
    out = tmp_path / "sens"
    assert run_script("sensitivity", [
        "--out", out, "--runs", "2", "--duration", "0.1", "--realistic",
        "--control-update", "rk4_held", "--resamples", "10", "--chunk", "64",
        "--jac-chunk", "64", "--no-progress", "--no-plots", "--host-devices", "1"]) == 0
    s = json.loads((out / "summary.json").read_text())
    assert list(s["sobol"]) == ["realistic"] and s["config"]["control_update"] == "rk4_held"
    assert "control_update=rk4_held" in s["setup"]["realistic"]
    with np.load(out / "samples_realistic.npz") as z:
        assert z["grad_x"].shape[0] == 2
