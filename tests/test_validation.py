"""Invalid scenarios are refused with a message naming the field and the valid range, before
anything is traced or compiled."""

import re

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxvs
from jaxvs import ScenarioError
from jaxvs.sim import rollout

SC = jaxvs.paper_scenario()
WALL = jaxvs.wall_scenario()

CASES = [
    (SC.replace(plant=SC.plant.replace(m1=-1.0)), r"plant\.m1 must be > 0"),
    (SC.replace(plant=SC.plant.replace(I2=0.0)), r"plant\.I2 must be > 0"),
    (SC.replace(controller=SC.controller.replace(K=np.diag([100.0, -5.0]))),
     r"controller\.K must be positive definite"),
    (SC.replace(controller=SC.controller.replace(Lambda=np.zeros((2, 2)))),
     r"controller\.Lambda must be positive definite"),
    (SC.replace(controller=SC.controller.replace(Gamma=-np.eye(7))),
     r"controller\.Gamma must be positive"),
    (SC.replace(gains=SC.gains.replace(Kk=np.array([30.0, 0.0]))), r"gains\.Kk must be > 0"),
    (SC.replace(camera=SC.camera.replace(depth=0.0)), r"camera\.depth must be > 0"),
    (SC.replace(camera_model=SC.camera_model.replace(focal=-0.008)),
     r"camera_model\.focal must be > 0"),
    (SC.replace(q0=np.array([0.5, 0.0]), path=SC.path.replace(radius=0.0)),
     None),  # filled below: object centred under the camera at q2 = 0
    (SC.replace(dt=0.02, duration=20.0), r"dt=0\.02 s is too large for the filter poles"),
    (SC.replace(gains=SC.gains.replace(b0=1e7, b1=6400.0)),
     r"too large for the filter poles of gains\.b0/gains\.b1"),
    (SC.replace(controller=SC.controller.replace(theta_hat0=np.ones(6))),
     r"controller\.theta_hat0 must have shape \(7,\)"),
    (SC.replace(controller=SC.controller.replace(Gamma=np.eye(6))),
     r"controller\.Gamma must have shape \(7, 7\)"),
    (SC.replace(q0=np.array([np.nan, 0.3])), r"q0 must be finite"),
    (SC.replace(duration=1.0005), r"duration must be a whole number of steps"),
    (SC.replace(dt=-1e-3), r"dt must be a positive finite number"),
    (SC.replace(force_mode=3), r"force_mode must be one of"),  # a string: when built, below
    (SC.replace(dtype="float16"), r"dtype must be one of"),
    (SC.replace(sensor=SC.sensor.replace(pixel_noise=-1.0)), r"sensor\.pixel_noise must be >= 0"),
    # the kinds are objects: a string (an old kind name) is no obstacle, path or arm
    (SC.replace(obstacle="wall"),
     r"obstacle must be an obstacle: jaxvs\.Obstacle\(\.\.\.\) \(a circle\) or "
     r"jaxvs\.Wall\(\.\.\.\), got str 'wall'"),
    (SC.replace(path="spiral"),
     r"path must be a path: jaxvs\.CirclePath\(\.\.\.\) or jaxvs\.LinePath\(\.\.\.\), "
     r"got str 'spiral'"),
    (SC.replace(plant="three_link"), r"plant must be an arm: jaxvs\.Plant\(\)"),
    # a straight wall and a line path (docs/model.md §4-§5)
    (WALL.replace(obstacle=WALL.obstacle.replace(normal=np.zeros(2))),
     r"obstacle\.normal \(a direction.*\) must be a non-zero vector, \|obstacle\.normal\| "
     r">= 1e-06"),
    (WALL.replace(obstacle=WALL.obstacle.replace(normal=np.array([np.inf, 1.0]))),
     r"obstacle\.normal must be finite"),
    (WALL.replace(obstacle=WALL.obstacle.replace(normal=np.ones(3))),
     r"obstacle\.normal must have shape \(2,\)"),
    (WALL.replace(path=WALL.path.replace(direction=np.array([0.0, 1e-9]))),
     r"path\.direction \(a direction.*\) must be a non-zero vector"),
    (WALL.replace(path=WALL.path.replace(amplitude=-0.1)), r"path\.amplitude must be >= 0"),
    (WALL.replace(path=WALL.path.replace(direction=np.array([np.nan, 1.0]))),
     r"path\.direction must be finite"),
]


def _singular_start():
    """A start where the object is centred in the image and q2 = 0: J is singular."""
    q0 = np.array([0.5, 0.0])
    p = jaxvs.model.camera.end_effector(SC.plant, q0)
    return SC.replace(q0=q0, path=SC.path.replace(center=np.asarray(p) - [0.2, 0.0]))


CASES[8] = (_singular_start(), r"q0 starts at a singular image Jacobian")


@pytest.mark.parametrize("scenario,pattern", CASES)
def test_invalid_scenario_is_refused_before_compiling(scenario, pattern):
    before = rollout.TRACE_COUNT[0]
    with pytest.raises(ScenarioError, match=pattern):
        jaxvs.simulate(scenario)
    with pytest.raises(ScenarioError, match=pattern):
        jaxvs.validate(scenario)
    assert rollout.TRACE_COUNT[0] == before


@pytest.mark.parametrize("field,value,pattern", [
    ("force_mode", "repulsive", r"^force_mode must be one of \('refractory', 'attractive', "
                                r"'off'\) \(a jaxvs\.ForceMode\), got 'repulsive'$"),
    ("integrator", "heun", r"^integrator must be one of \('rk4', 'euler'\) \(a "
                           r"jaxvs\.Integrator\), got 'heun'$"),
])
def test_an_unknown_option_string_is_refused_when_the_scenario_is_built(field, value, pattern):
    """The static options are kinds (str-enums): their strings are turned into kinds when the
    scenario is built, so an unknown string is refused there, before anything compiles."""
    before = rollout.TRACE_COUNT[0]
    for build in (lambda: SC.replace(**{field: value}), lambda: jaxvs.Scenario(**{field: value}),
                  lambda: jaxvs.paper_scenario(**{field: value})):
        with pytest.raises(ScenarioError, match=pattern):
            build()
    assert rollout.TRACE_COUNT[0] == before


def test_a_kind_has_only_its_own_fields():
    """The kinds are classes: a wall has no radius (the old check "obstacle.radius must be 0
    for a wall"), and no path or obstacle takes a ``kind`` (the class is the kind)."""
    with pytest.raises(TypeError, match="radius"):
        WALL.obstacle.replace(radius=0.05)
    with pytest.raises(TypeError, match="radius"):
        jaxvs.Wall(radius=0.05)
    with pytest.raises(TypeError, match="kind"):
        jaxvs.Obstacle(kind="wall", normal=np.array([0.0, 1.0]))
    with pytest.raises(TypeError, match="kind"):
        jaxvs.CirclePath(kind="line", radius=0.2)


def test_paper_scenario_validates_its_changes():
    with pytest.raises(ScenarioError, match=r"plant\.m2 must be > 0"):
        jaxvs.paper_scenario(plant=jaxvs.Plant(m2=0.0))


def test_batched_leaves_are_checked_elementwise():
    ok = SC.replace(plant=SC.plant.replace(m1=np.array([20.0, 25.0])))
    jaxvs.validate(ok)
    bad = SC.replace(plant=SC.plant.replace(m1=np.array([20.0, -25.0])))
    with pytest.raises(ScenarioError, match=r"plant\.m1 must be > 0, got min -25"):
        jaxvs.validate(bad)


def test_simulate_arguments_are_checked():
    with pytest.raises(ValueError, match="save_every"):
        jaxvs.simulate(SC, save_every=-1)
    with pytest.raises(ValueError, match="checkpoint_every"):
        jaxvs.simulate(SC, checkpoint_every=1.5)


def test_static_fields_are_checked_under_tracing():
    """Static fields change the program, so they are checked even inside jit/vmap."""
    with pytest.raises(ScenarioError, match="dt must be a positive finite number"):
        jax.jit(lambda m: jaxvs.simulate(SC.replace(dt=-1e-3, plant=SC.plant.replace(m1=m)),
                                         save_every=0).metrics.ise)(23.9)
    with pytest.raises(ScenarioError, match="dt is static"):
        jaxvs.simulate(SC.replace(dt=jnp.float32(1e-3)))


@pytest.mark.slow
def test_numpy_float_dt_is_accepted():
    r = jaxvs.simulate(SC.replace(dt=np.float32(1e-3), duration=0.01), save_every=0)
    assert int(r.metrics.status) == 0


def test_batched_leaf_without_vmap_is_refused():
    bad = SC.replace(plant=SC.plant.replace(m1=np.array([20.0, 25.0])))
    with pytest.raises(ScenarioError, match=r"plant\.m1 has shape \(2,\).*jax\.vmap"):
        jaxvs.simulate(bad)


def test_noise_without_key_is_refused():
    with pytest.raises(ScenarioError, match="pixel_noise > 0 needs a key"):
        jaxvs.simulate(SC.replace(sensor=SC.sensor.replace(pixel_noise=0.5), duration=0.01))


@pytest.mark.slow
@pytest.mark.parametrize("change", [
    lambda s: s.replace(plant=s.plant.replace(m1=-1.0)),
    lambda s: s.replace(controller=s.controller.replace(K=np.diag([100.0, -5.0]))),
    lambda s: s.replace(gains=s.gains.replace(b0=1e7, b1=6400.0)),
    lambda s: s.replace(sensor=s.sensor.replace(pixel_noise=0.5)),     # noise but no key
    lambda s: s.replace(q0=np.array([np.nan, 0.3])),
])
def test_invalid_values_under_vmap_give_a_status_code(change):
    """Under vmap values cannot raise: an invalid run gets Status.INVALID_INPUT (time 0) and
    NaN metrics, and does not disturb a valid run in the same batch."""
    sc = SC.replace(duration=0.05)
    bad = change(sc)
    both = jax.tree_util.tree_map(lambda a, b: np.stack([np.asarray(a, np.float64),
                                                         np.asarray(b, np.float64)]), sc, bad)
    m = jax.vmap(lambda s: jaxvs.simulate(s, save_every=0).metrics)(both)
    good = jaxvs.simulate(sc, save_every=0).metrics
    assert int(m.status[0]) == 0 and int(m.status[1]) == int(jaxvs.Status.INVALID_INPUT)
    assert float(m.t_fail[1]) == 0.0 and np.isnan(float(m.ise[1]))
    assert jaxvs.describe_status(int(m.status[1])).startswith("invalid input")
    np.testing.assert_allclose(m.ise[0], good.ise, rtol=1e-6)


@pytest.mark.slow
def test_wall_fields_under_vmap():
    """Under vmap a zero wall normal, or a zero direction of the line path, gives
    Status.INVALID_INPUT to its run only. (A circle has no normal and a circle path no
    direction: tests/test_contour.py.)"""
    sc = WALL.replace(duration=0.05)
    bad_normal = sc.replace(obstacle=sc.obstacle.replace(normal=np.zeros(2)))
    bad_direction = sc.replace(path=sc.path.replace(direction=np.zeros(2)))
    runs = jax.tree_util.tree_map(lambda *a: np.stack([np.asarray(x, np.float64) for x in a]),
                                  sc, bad_normal, bad_direction)
    m = jax.vmap(lambda s: jaxvs.simulate(s, save_every=0).metrics)(runs)
    bad = int(jaxvs.Status.INVALID_INPUT)
    assert [int(s) for s in m.status] == [0, bad, bad]


@pytest.mark.slow
def test_a_scenario_closed_over_by_a_jit_is_checked_and_runs():
    """A concrete scenario closed over by the caller's ``jit`` (only the noise key traced):
    the start check's arithmetic is evaluated eagerly, so a valid scenario runs (float64: to
    1e-9 of the direct call, a different program, with the scenario's values as constants)
    and a singular start is refused with its message, as in a direct call."""
    sc = jaxvs.paper_scenario(duration=0.05, dtype="float64", sensor=jaxvs.Sensor(pixel_noise=0.5))
    k = jax.random.key(0)
    got = jax.jit(lambda k: jaxvs.simulate(sc, key=k, save_every=0).metrics.ise)(k)
    want = jaxvs.simulate(sc, key=k, save_every=0).metrics.ise
    np.testing.assert_allclose(got, want, rtol=1e-9)
    bad = _singular_start()
    with pytest.raises(ScenarioError, match=r"q0 starts at a singular image Jacobian"):
        jax.jit(lambda: jaxvs.simulate(bad, save_every=0).metrics.ise)()


@pytest.mark.parametrize("scenario,got", [(None, "NoneType None"), ("paper", "str 'paper'"),
                                          ({}, "dict {}")])
def test_simulate_refuses_what_is_not_a_scenario(scenario, got):
    with pytest.raises(ScenarioError, match=re.escape(
            f"scenario must be a jaxvs.Scenario (e.g. jaxvs.paper_scenario()), got {got}")):
        jaxvs.simulate(scenario)


KEY = r"key must be a PRNG key: jax\.random\.key\(seed\), or jax\.random\.PRNGKey\(seed\) " \
      r"\(uint32 of shape \(2,\)\), got "


@pytest.mark.parametrize("key,pattern", [
    (42, KEY + "int 42"),
    (np.zeros(3, np.uint32), KEY + r"an array of shape \(3,\) and dtype uint32"),
    (np.zeros(2), KEY + r"an array of shape \(2,\) and dtype float64"),
    (jax.random.split(jax.random.key(0), 2),
     r"key must be one PRNG key \(shape \(\)\), got a key array of shape \(2,\): a batch of runs "
     r"takes one key each under jax\.vmap"),
])
def test_a_bad_key_is_named_before_compiling(key, pattern):
    before = rollout.TRACE_COUNT[0]
    sc = SC.replace(sensor=SC.sensor.replace(pixel_noise=0.5), duration=0.01)
    with pytest.raises(ScenarioError, match=f"^{pattern}$"):
        jaxvs.simulate(sc, key=key)
    assert rollout.TRACE_COUNT[0] == before


def test_save_every_beyond_the_run_and_numpy_integers():
    """save_every larger than the run's samples is refused as the command line refuses it
    (it kept the t = 0 sample only); NumPy integers are integers."""
    before = rollout.TRACE_COUNT[0]
    with pytest.raises(ScenarioError, match=r"^save_every must be at most the number of steps "
                                            r"of the run \(duration / dt = 10\), got 50$"):
        jaxvs.simulate(SC.replace(duration=0.01), save_every=50)
    digital = SC.replace(duration=0.01, control_period=0.002)
    with pytest.raises(ScenarioError, match=r"control ticks of the run \(duration / "
                                            r"control_period = 5\), got 6$"):
        jaxvs.simulate(digital, save_every=6)
    with pytest.raises(ScenarioError, match="save_every must be an integer >= 0, got True"):
        jaxvs.simulate(SC, save_every=True)
    assert rollout.TRACE_COUNT[0] == before
    out = jax.eval_shape(lambda: jaxvs.simulate(SC.replace(duration=0.01),
                                                save_every=np.int64(5),
                                                checkpoint_every=np.int32(0)))
    assert out.t.shape == (3,)


def test_a_value_that_overflows_the_dtype_is_refused_before_compiling():
    """m1 = 1e300 is finite in float64 but +inf in the float32 run: refused by validate
    (it compiled and gave INVALID_INPUT); the float64 scenario takes it."""
    before = rollout.TRACE_COUNT[0]
    big = SC.replace(plant=SC.plant.replace(m1=1e300))
    msg = (r"^plant\.m1 = 1e\+300 overflows float32, the scenario's dtype \(largest finite "
           r"value 3\.403e\+38\): give a smaller value or dtype='float64'$")
    with pytest.raises(ScenarioError, match=msg):
        jaxvs.validate(big)
    with pytest.raises(ScenarioError, match=msg):
        jaxvs.simulate(big)
    jaxvs.validate(big.replace(dtype="float64"))
    assert rollout.TRACE_COUNT[0] == before


def test_describe_status_takes_one_code_and_names_a_bad_one():
    assert jaxvs.describe_status(np.int32(2)) == "joint speed above max_joint_speed"
    assert jaxvs.describe_status(np.array(0)) == "ok"
    assert jaxvs.describe_status(3) == "non-finite state; joint speed above max_joint_speed"
    with pytest.raises(jaxvs.StatusError, match=r"^status code 1024 is not a jaxvs\.Status bit "
                                                r"mask: valid codes lie in \[0, 31\], made of "
                                                r"NONFINITE=1, OVERSPEED=2, "):
        jaxvs.describe_status(1024)
    with pytest.raises(jaxvs.StatusError, match="status code -1 is not"):
        jaxvs.describe_status(-1)
    with pytest.raises(jaxvs.StatusError, match=r"one run's status code, got an array of shape "
                                                r"\(2,\); for a batch: \[describe_status\(s\) "
                                                r"for s in status\]"):
        jaxvs.describe_status(np.array([0, 2]))
    for bad in (1.5, True, "2"):
        with pytest.raises(jaxvs.StatusError, match="a status code is an integer"):
            jaxvs.describe_status(bad)
