"""A user's own law, written here and not in the library, through the study and tuning layer:
:func:`jaxvs.simulate`, a Monte Carlo study, a grid over its own gains, an uncertainty model on
its gains and a tuning step whose gradient with respect to its gains equals a central
difference, on the paper's two-link arm (n = 2, one image point) and on the three-link preset
(n = 3, two points: J is 4 × 3 and Kp applies per point). The law's leaves are addressed by
their dotted names (``controller.Kd``, ``controller.Kp[0]``) as the paper's are by ``K``.

The law is the transpose-Jacobian image-space PD law with gravity compensation from the
controller's model, ``tau = J^T Kp e - Kd q' + g(q; theta^0)`` (docs/guides/custom_controller.md),
its gains tuned by hand so that it tracks (a grid of Kp x Kd on both arms: Kp = 0.03
N m/px², Kd = 60 N m s/rad keep the image error within 4 px (n = 2) and 11 px (n = 3) over
the first 3 s, from 116 px and 0 px).

Tolerances (float64):
- BATCH_RTOL = 1e-12: a study's batch runs the operations of single runs; XLA may fuse them
  differently (a few ulps carried over a short run), as in tests/test_nlink_studies.py.
- FD (central differences of the batch objective J in the unconstrained log-gains, step
  H_FD = 1e-4): over the short horizon no run enters the obstacle's r-zone (checked), so J is
  smooth in the gains. Truncation O(H² J''') (measured: the error falls 100-fold from
  H = 1e-3 to 1e-4) and round-off ~ 1e-14 J / (H |dJ|) (J sums 200 steps; the smallest
  component, n = 3, has |dJ| / J ~ 2.5e-3: ~ 4e-8) give a measured largest relative error of
  5e-8 (up to 7e-7 at H = 1e-5, where round-off dominates); RTOL_FD = 1e-6 leaves a margin
  of 20; ATOL_FD = 1e-9 of the largest component for components near zero.
"""

import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxvs
from jaxvs import studies, tuning
from jaxvs.errors import StudyError, TuningError, UncertaintyError
from jaxvs.sim import rollout
from jaxvs.sim.batch import take
from jaxvs.studies.axes import axis_targets, set_axis
from jaxvs.studies.uncertainty import Normal, UncertaintyModel, Uniform

DURATION = 0.2  # s: every run of this file (one compiled program per kind of call and arm)
TRANSIENT = 0.1  # s: max_err over the last 0.1 s
BATCH_RTOL = 1e-12
H_FD, RTOL_FD, ATOL_FD = 1e-4, 1e-6, 1e-9
KP, KD = 3e-2, 60.0  # tuned by hand (module docstring)


class PDGravity(jaxvs.Controller):
    """``tau = J^T Kp e - Kd q' + g(q; theta_hat0)``: Kp (2,) N m/px² on each point's image
    error (x, y), Kd (n,) N m s/rad, theta_hat0 (p,) the gravity model. No state."""

    Kp: jax.Array = jaxvs.array_field([KP, KP])
    Kd: jax.Array = jaxvs.array_field([KD, KD])
    theta_hat0: jax.Array = jaxvs.array_field(np.asarray(jaxvs.Plant().theta()))

    def torque(self, obs, state):
        return (obs.J.T @ (jnp.tile(self.Kp, obs.m) * obs.e) - self.Kd * obs.dq
                + obs.gravity(self.theta_hat0))


class PDMatrix(PDGravity):
    """The same law with a matrix damping Kd (n, n): a square 2-D leaf, addressed on its
    diagonal."""

    Kd: jax.Array = jaxvs.array_field(KD * np.eye(2))

    def torque(self, obs, state):
        return (obs.J.T @ (jnp.tile(self.Kp, obs.m) * obs.e) - self.Kd @ obs.dq
                + obs.gravity(self.theta_hat0))


@functools.lru_cache(maxsize=None)
def base(n):
    """The PD law on the paper's arm (n = 2) or the three-link preset (n = 3), float64."""
    if n == 2:
        return jaxvs.paper_scenario(dtype="float64", duration=DURATION, transient=TRANSIENT,
                                    controller=PDGravity())
    sc = jaxvs.three_link_scenario(dtype="float64", duration=DURATION, transient=TRANSIENT)
    law = PDGravity(Kd=np.full(3, KD), theta_hat0=np.asarray(sc.plant.theta()))
    return jaxvs.validate(sc.replace(controller=law))


def single(sc):
    return jaxvs.simulate(sc, save_every=0).metrics


def leaves(sc):
    from jaxvs.sim.scenario import _field_values

    return {k: np.asarray(v, np.float64) for k, v in _field_values(sc)}


def changed(batch, sc):
    """The leaves of ``batch`` (leading run axis) that differ from ``sc`` in some run."""
    b = leaves(sc)
    return sorted(k for k, v in leaves(batch).items()
                  if not np.array_equal(v, np.broadcast_to(b[k], v.shape)))


def assert_single_runs(batch, metrics, n_runs):
    """Every run of a study has the metrics of jaxvs.simulate on the same scenario."""
    for i in range(n_runs):
        one = single(take(batch, i))
        assert int(one.status) == int(metrics["status"][i]) == 0
        for k in ("ise", "effort", "max_tau", "max_err"):
            np.testing.assert_allclose(metrics[k][i], float(getattr(one, k)), rtol=BATCH_RTOL,
                                       err_msg=f"run {i}, {k}")


# --- addressing and refusals: nothing compiles --------------------------------------------------

@pytest.mark.parametrize("n", [2, 3])
def test_the_laws_leaves_are_addressed_by_name_and_refused_naming_them(n):
    traces = rollout.TRACE_COUNT[0]
    sc = base(n)
    assert axis_targets("controller.Kd", sc) == [("controller.Kd", j) for j in range(n)]
    assert axis_targets("controller.Kp[1]", sc) == [("controller.Kp", 1)]
    pz = tuning.parametrize("controller.Kd,controller.Kp", sc)
    assert pz.sizes == (("controller.Kd", n), ("controller.Kp", 2))
    leaves_text = r"\(its leaves: controller\.Kp, controller\.Kd, controller\.theta_hat0\)"
    with pytest.raises(StudyError, match=r"unknown field name 'K': the control law PDGravity "
                                         r"has no leaf K " + leaves_text):
        studies.gain_grid(sc, {"K": [50.0]})
    with pytest.raises(StudyError, match=r"index 2 out of range for controller\.Kp \(size 2: "
                                         r"indices 0 to 1\) in 'controller\.Kp\[2\]'"):
        studies.gain_grid(sc, {"controller.Kp[2]": [1.0]})
    with pytest.raises(StudyError, match=r"unknown field name 'Kd' \(the law's leaf is "
                                         r"'controller\.Kd'\)"):
        studies.gain_grid(sc, {"Kd": [1.0]})
    # an uncertainty model is built before its base: controller.* names are checked there
    model = UncertaintyModel({"controller.K": Uniform(5)})
    with pytest.raises(UncertaintyError, match=r"controller\.K: not a field of this scenario .*"
                                               r"the control law PDGravity has no leaf K "
                                               + leaves_text):
        model.check_shapes(sc)
    with pytest.raises(UncertaintyError, match=r"^K: not a field of this scenario .*the "
                                               r"control law PDGravity has no leaf K"):
        studies.monte_carlo(sc, {"K": Uniform(5)}, 2, progress=False)
    with pytest.raises(TuningError, match=r"unknown gain name 'K'; tunable gains are Mm, Bb, Kk, "
                                          r"b0, b1, or a leaf of the control law PDGravity by "
                                          r"its dotted name \(controller\.Kp, controller\.Kd, "
                                          r"controller\.theta_hat0\)"):
        tuning.tune(sc, "K,controller.Kd", iters=1, progress=False)
    with pytest.raises(TuningError, match=r"tune names a gain twice"):
        tuning.parametrize("Kk,gains.Kk", sc)
    assert rollout.TRACE_COUNT[0] == traces


@pytest.mark.parametrize("n", [2, 3])
def test_a_square_leaf_of_the_law_is_a_matrix_gain_on_its_diagonal(n):
    sc = base(n)
    sc = sc.replace(controller=PDMatrix(Kp=sc.controller.Kp, Kd=KD * np.eye(n),
                                        theta_hat0=sc.controller.theta_hat0))
    assert axis_targets("controller.Kd", sc) == [("controller.Kd", j) for j in range(n)]
    batch = studies.constant_build(sc)(np.arange(2))
    out = set_axis(batch, f"controller.Kd[{n - 1}]", [10.0, 20.0])
    np.testing.assert_array_equal(out.controller.Kd[:, n - 1, n - 1], [10.0, 20.0])
    assert np.count_nonzero(out.controller.Kd[1] - KD * np.eye(n)) == 1
    out = set_axis(batch, "controller.Kd", [10.0, 20.0])
    np.testing.assert_array_equal(out.controller.Kd[1], 20.0 * np.eye(n))
    pz = tuning.parametrize("controller.Kd", sc)
    assert pz.sizes == (("controller.Kd", n),)
    kd = np.asarray(pz.apply(pz.params_from_values({"controller.Kd": np.arange(1.0, n + 1)}),
                             sc).controller.Kd)
    np.testing.assert_allclose(kd, np.diag(np.arange(1.0, n + 1)), rtol=1e-6)
    m = UncertaintyModel({"controller.Kd[0]": Uniform(10)}).sample(sc, 0, np.arange(3))
    assert changed(m, sc) == ["controller.Kd"]
    assert np.count_nonzero(m.controller.Kd[:, 1:, :]) == (n - 1) * 3  # the rest of the diagonal


# --- simulate, a Monte Carlo study, a grid and an uncertainty model on the law's gains ----------

@pytest.mark.slow
@pytest.mark.parametrize("n", [2, 3])
def test_the_law_tracks_and_its_studies_equal_single_runs(n):
    """The law tracks (image error below 10 px over the last 0.1 s, from 116 px for n = 2);
    a Monte Carlo study with an uncertainty model on its own gains and the plant, and a grid
    over its own gains, run through the study engine with every run's metrics those of
    jaxvs.simulate on the same scenario."""
    sc = base(n)
    one = single(sc)
    assert int(one.status) == 0 and float(one.max_err) < 10.0 and np.isnan(one.param_error)
    r = jaxvs.simulate(sc, save_every=10)
    assert r.theta_hat.shape == (r.t.shape[0], 0)  # a law without a parameter estimate
    # Monte Carlo: the law's damping (every entry) and one entry of Kp, and the plant
    model = {"controller.Kd": Uniform(10), "controller.Kp[0]": Normal(3e-3),
             "plant.payload": Uniform(low=0.0, high=1.0)}
    mc, res = jaxvs.monte_carlo(sc, model, 4, seed=3, chunk=4, progress=False)
    batch = mc.build(np.arange(4))
    assert changed(batch, sc) == ["controller.Kd", "controller.Kp", "plant.payload"]
    kd = batch.controller.Kd
    assert kd.shape == (4, n) and np.all(np.abs(kd / KD - 1) <= 0.1) and np.ptp(kd[:, 0]) > 0
    np.testing.assert_array_equal(batch.controller.Kp[:, 1], KP)
    assert np.ptp(batch.controller.Kp[:, 0]) > 0
    assert mc.model.dimension_labels(sc) == [f"controller.Kd[{j}]" for j in range(n)] + [
        "controller.Kp[0]", "plant.payload"]
    assert res.config["uncertainty"]["controller.Kd"]["dist"] == "Uniform"
    assert res.config["base"]["controller.Kd"] == [KD] * n
    assert_single_runs(batch, res.metrics, 4)
    assert res.metrics["ise"].std() > 0
    # a grid over its own gains (the same compiled program: the base's static fields)
    grid, gres = jaxvs.gain_grid(sc, {"controller.Kd": [30.0, 90.0],
                                      "controller.Kp[0]": [1e-2, 5e-2]}, chunk=4,
                                 progress=False)
    gb = grid.build(np.arange(4))
    assert changed(gb, sc) == ["controller.Kd", "controller.Kp"]
    np.testing.assert_array_equal(gb.controller.Kd, np.repeat([30.0, 30.0, 90.0, 90.0],
                                                              n).reshape(4, n))
    np.testing.assert_array_equal(gb.controller.Kp, [[1e-2, KP], [5e-2, KP], [1e-2, KP],
                                                     [5e-2, KP]])
    assert gres.config["axes"] == {"controller.Kd": [30.0, 90.0], "controller.Kp[0]":
                                   [1e-2, 5e-2]}
    assert_single_runs(gb, gres.metrics, 4)
    assert np.unique(gres.metrics["ise"]).size == 4
    # an axis on a gain the model samples is refused, naming both
    with pytest.raises(StudyError, match=r"grid axis 'controller\.Kd\[0\]' sets controller\.Kd, "
                                         r"which the uncertainty model samples"):
        studies.GainGrid(sc, {"controller.Kd[0]": [1.0]}, model=model, mc_runs=2)


# --- tuning: the gradient with respect to the law's own gains -----------------------------------

@functools.lru_cache(maxsize=None)
def _objective(n):
    sc = base(n)
    batch = tuning.plant_batch(sc, 0, 2)
    pz = tuning.parametrize("controller.Kd,controller.Kp", sc, dtype=np.float64)
    obj = tuning.Objective(horizon=DURATION, checkpoint_every=0)
    return batch, pz, obj, tuning.BatchObjective(pz, batch, obj, mode="forward")


def _fd(f, pz):
    out = []
    for s in pz.specs:
        for k in range(np.size(pz.init[s.name])):
            vals = []
            for sign in (1, -1):
                p = dict(pz.init)
                p[s.name] = pz.init[s.name].at[k].add(sign * H_FD)
                vals.append(float(f.value(p)[0]))
            out.append((vals[0] - vals[1]) / (2 * H_FD))
    return np.array(out)


@pytest.mark.slow
@pytest.mark.parametrize("n", [2, 3])
def test_the_gradient_wrt_the_laws_gains_equals_a_central_difference_and_tune_steps(n):
    batch, pz, obj, f = _objective(n)
    val, g, info = f.value_and_grad(pz.init)
    assert int(info["n_masked"]) == 0
    assert np.all(np.asarray(info["metrics"].zone_penalty) == 0)  # smooth: no r-zone entry
    flat = np.concatenate([np.ravel(g[s.name]) for s in pz.specs])
    assert flat.shape == (n + 2,) and np.all(np.abs(flat) > 0)
    ref = _fd(f, pz)
    tol = RTOL_FD * np.abs(ref) + ATOL_FD * np.abs(ref).max()
    assert np.all(np.abs(flat - ref) <= tol), np.max(np.abs(flat - ref) / np.abs(ref))
    # a tuning step on the law's gains (the same compiled programs), its outputs by name
    res = jaxvs.tune(batch, tune_spec="controller.Kd,controller.Kp", objective=obj, iters=2,
                     lr=0.05, mode="forward", progress=False)
    assert res.history["loss"][0] == pytest.approx(float(val), rel=1e-12)
    assert np.all(np.isfinite(res.history["grad_norm"]))
    assert set(res.gains) == {"controller.Kd", "controller.Kp"}
    assert len(res.gains["controller.Kd"]) == n
    gains = res.tuned_gains()
    assert list(gains) == ["Mm", "Bb", "Kk", "b0", "b1", "controller.Kd", "controller.Kp"]
    np.testing.assert_allclose(gains["controller.Kd"], res.gains["controller.Kd"], rtol=1e-12)
    assert np.asarray(res.tuned_scenario().controller.Kd).shape == (n,)
    if n == 2:  # the tuned gain set evaluates as the parameters do
        a = tuning.evaluate(gains, batch, obj)["objective"]
        b = tuning.evaluate(res.params, batch, obj, res.parametrization)["objective"]
        assert a == pytest.approx(b, rel=1e-12)
