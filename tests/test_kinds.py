"""The kinds as objects (paths, obstacles, the static options, the control law's state) and
the field addressing of jaxvs.sim.fields, each against a direct formula or a literal table.
No simulation: everything here is NumPy or eager JAX on a few values (float64)."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxvs
from jaxvs.sim import closed_loop, fields

RTOL = 1e-12
T = np.array([0.0, 0.4, 1.7, 6.0])  # s
P = np.array([[0.5, -0.3], [0.1, -0.7], [0.72, -0.61], [0.3, 0.2]])  # end-effector points, m


# --- paths ------------------------------------------------------------------------------------

def test_circle_path_position_against_the_formula():
    """s_o(t) = c + rho (cos(w t + ph), sin(w t + ph))."""
    path = jaxvs.CirclePath(center=np.array([0.4, -0.5]), radius=0.15, omega=0.8, phase=0.3)
    a = 0.8 * T + 0.3
    want = np.array([0.4, -0.5]) + 0.15 * np.stack([np.cos(a), np.sin(a)], -1)
    np.testing.assert_allclose(path.position(T), want, rtol=RTOL)
    np.testing.assert_allclose(path.position_np(T), want, rtol=RTOL)
    assert path.KIND == "circle" and type(path.position_np(T)) is np.ndarray


def test_line_path_position_against_the_formula():
    """s_o(t) = c + A sin(w t + ph) u, u = direction / |direction| (a non-unit direction)."""
    path = jaxvs.line_path((0.5, -0.45), (3.0, 4.0), 0.2, omega=1.1, phase=-0.2)
    assert isinstance(path, jaxvs.LinePath) and path.KIND == "line"
    s = 0.2 * np.sin(1.1 * T - 0.2)
    want = np.array([0.5, -0.45]) + s[:, None] * np.array([0.6, 0.8])
    np.testing.assert_allclose(path.position(T), want, rtol=RTOL)
    np.testing.assert_allclose(path.position_np(T), want, rtol=RTOL)


def test_position_np_is_position_on_batched_leaves():
    """position_np (host NumPy) equals the loop's position (jnp) with batch axes on the
    leaves, t broadcasting against them."""
    rng = np.random.default_rng(1)
    c = rng.uniform(-0.5, 0.5, (3, 2))
    circle = jaxvs.CirclePath(center=c, radius=rng.uniform(0.1, 0.3, 3),
                              omega=rng.uniform(0.5, 2.0, 3), phase=rng.uniform(-1, 1, 3))
    line = jaxvs.LinePath(center=c, direction=rng.normal(size=(3, 2)),
                          amplitude=rng.uniform(0.1, 0.3, 3), omega=rng.uniform(0.5, 2.0, 3),
                          phase=rng.uniform(-1, 1, 3))
    for path in (circle, line):
        for t in (0.0, 2.3):
            np.testing.assert_allclose(path.position_np(t), path.position(t), rtol=RTOL,
                                       atol=1e-15)
        np.testing.assert_allclose(jaxvs.model.target.position(path, 2.3), path.position(2.3),
                                   rtol=0)


# --- obstacles --------------------------------------------------------------------------------

def test_circle_obstacle_distance_against_the_formula():
    """|d| = |c - p| - rho, d_hat = (c - p) / |c - p| (towards the obstacle)."""
    ob = jaxvs.Obstacle(center=np.array([0.67, -0.6]), radius=0.05)
    v = np.array([0.67, -0.6]) - P
    dc = np.linalg.norm(v, axis=-1)
    dist, d_hat = ob.distance(P)
    np.testing.assert_allclose(dist, dc - 0.05, rtol=RTOL)
    np.testing.assert_allclose(d_hat, v / dc[:, None], rtol=RTOL)
    np.testing.assert_allclose(ob.distance_np(P), dc - 0.05, rtol=RTOL)
    assert ob.KIND == "circle"


def test_wall_distance_against_the_formula():
    """|d| = n_hat . (p - c) (signed: negative behind the wall), d_hat = -n_hat."""
    wall = jaxvs.Wall(center=np.array([0.2, -0.5]), normal=np.array([-1.0, 2.0]))
    n = np.array([-1.0, 2.0]) / np.sqrt(5.0)
    want = (P - [0.2, -0.5]) @ n
    assert want.min() < 0 < want.max()  # points on both sides
    dist, d_hat = wall.distance(P)
    np.testing.assert_allclose(dist, want, rtol=RTOL)
    np.testing.assert_allclose(d_hat, np.broadcast_to(-n, P.shape), rtol=RTOL)
    np.testing.assert_allclose(wall.distance_np(P), want, rtol=RTOL)
    assert wall.KIND == "wall"


def test_distance_np_is_distance_on_batched_leaves():
    rng = np.random.default_rng(2)
    obs = (jaxvs.Obstacle(center=rng.uniform(0, 1, (4, 2)), radius=rng.uniform(0, 0.1, 4)),
           jaxvs.Wall(center=rng.uniform(0, 1, (4, 2)), normal=rng.normal(size=(4, 2))))
    for ob in obs:
        np.testing.assert_allclose(ob.distance_np(P), ob.distance(P)[0], rtol=RTOL, atol=1e-15)
        np.testing.assert_allclose(jaxvs.model.impedance.obstacle_distance(ob, P)[0],
                                   ob.distance(P)[0], rtol=0)


@pytest.mark.parametrize("mode", ["attractive", "refractory"])
def test_equilibrium_np_against_the_static_balance(mode):
    """The impedance filter's static equilibrium of docs/model.md §5: a point at distance a
    moves (along the distance direction) to a' = a + (r - a) k / (k + K_k), where the force
    acts (everywhere when attractive, inside r when refractory), for either kind."""
    k, kk, r = 300.0, 30.0, 0.1
    runs = 1
    s = P[None]  # (runs, points, 2)
    for ob in (jaxvs.Obstacle(center=np.array([[0.67, -0.6]]), radius=np.array([0.05]),
                              r=np.array([r]), stiffness=np.array([k])),
               jaxvs.Wall(center=np.array([[0.2, -0.5]]), normal=np.array([[-1.0, 2.0]]),
                          r=np.array([r]), stiffness=np.array([k]))):
        a = ob.distance_np(s)
        moved = ob.equilibrium_np(s, jaxvs.ForceMode(mode), np.full(runs, kk))
        want = a + (r - a) * k / (k + kk)
        if mode == "refractory":
            want = np.where(a < r, want, a)
        np.testing.assert_allclose(ob.distance_np(moved), want, rtol=1e-12, atol=1e-14)
        # along the distance direction: the step is parallel to d_hat
        step = (moved - s)[0]
        d_hat = np.asarray(ob.distance(s[0])[1])
        np.testing.assert_allclose(step[:, 0] * d_hat[:, 1] - step[:, 1] * d_hat[:, 0], 0.0,
                                   atol=1e-14)


# --- the static options -----------------------------------------------------------------------

@pytest.mark.parametrize("kind,values", [
    (jaxvs.ForceMode, ("refractory", "attractive", "off")),
    (jaxvs.Integrator, ("rk4", "euler")),
    (jaxvs.ControlUpdate, ("rk4", "rk4_held", "euler")),
])
def test_option_kinds_take_their_strings_and_compare_equal(kind, values):
    assert tuple(m.value for m in kind) == values
    for v in values:
        m = kind(v)
        assert isinstance(m, kind) and m is kind(m)
        assert m == v and v == m and hash(m) == hash(v)
        assert str(m) == v and f"{m}" == v
    with pytest.raises(ValueError):
        kind("no such option")


def test_a_scenario_of_strings_is_the_scenario_of_kinds():
    """Strings are turned into kinds when a scenario is built: the two scenarios have the same
    treedef (the same compiled program) and compare equal field by field."""
    opts = dict(force_mode="attractive", integrator="euler", control_update="rk4_held",
                control_period=2e-3)
    kinds = dict(force_mode=jaxvs.ForceMode.ATTRACTIVE, integrator=jaxvs.Integrator.EULER,
                 control_update=jaxvs.ControlUpdate.RK4_HELD, control_period=2e-3)
    a, b = jaxvs.Scenario(**opts), jaxvs.Scenario(**kinds)
    ta, tb = jax.tree_util.tree_structure(a), jax.tree_util.tree_structure(b)
    assert ta == tb and hash(ta) == hash(tb)
    for name, kind in (("force_mode", jaxvs.ForceMode), ("integrator", jaxvs.Integrator),
                       ("control_update", jaxvs.ControlUpdate)):
        assert type(getattr(a, name)) is kind and getattr(a, name) == opts[name]
    # replace and the presets normalise too
    c = jaxvs.paper_scenario().replace(force_mode="off")
    assert c.force_mode is jaxvs.ForceMode.OFF
    assert jax.tree_util.tree_structure(c) == jax.tree_util.tree_structure(
        jaxvs.paper_scenario(force_mode=jaxvs.ForceMode.OFF))
    assert jaxvs.sim.scenario.scenario_to_dict(a)["force_mode"] == "attractive"


# --- field addressing -------------------------------------------------------------------------

PAPER_SHAPES = {
    "plant.m1": (), "plant.m2": (), "plant.lc1": (), "plant.lc2": (), "plant.I1": (),
    "plant.I2": (), "plant.l1": (), "plant.l2": (), "plant.gravity": (), "plant.payload": (),
    "plant.payload_step": (), "plant.payload_time": (), "plant.friction_viscous": (2,),
    "plant.friction_coulomb": (2,), "camera.focal": (), "camera.scale": (), "camera.depth": (),
    "camera_model.focal": (), "camera_model.scale": (), "camera_model.depth": (),
    "path.center": (2,), "path.radius": (), "path.omega": (), "path.phase": (),
    "obstacle.center": (2,), "obstacle.radius": (), "obstacle.r": (), "obstacle.stiffness": (),
    "controller.Lambda": (2, 2), "controller.K": (2, 2), "controller.Gamma": (7, 7),
    "controller.L": (7, 7), "controller.theta_hat0": (7,), "gains.Mm": (2,), "gains.Bb": (2,),
    "gains.Kk": (2,), "gains.b0": (), "gains.b1": (), "q0": (2,), "dq0": (2,), "xi_d": (2,),
    "sensor.frame_rate": (), "sensor.latency": (), "sensor.pixel_noise": (),
    "sensor.quantize": (), "sensor.image_size": (2,), "actuator.tau_max": (2,),
    "transient": (), "max_joint_speed": (), "min_det_rel": ()}


def _check_leaves(sc, shapes):
    """Every array leaf is named, in field order, with its own shape."""
    assert list(shapes) == [name for name, _ in fields.leaves(sc)]
    for name, v in fields.leaves(sc):
        assert np.shape(v) == shapes[name], name


def test_shapes_of_the_paper_pattern_and_three_link_scenarios():
    paper = jaxvs.paper_scenario()
    assert fields.shapes(paper) == PAPER_SHAPES
    assert list(fields.shapes(paper)) == list(PAPER_SHAPES)  # field order
    assert jaxvs.sim.scenario.field_shapes(paper) == PAPER_SHAPES
    assert jaxvs.sim.scenario.FIELD_SHAPES == PAPER_SHAPES
    _check_leaves(paper, PAPER_SHAPES)

    pattern = jaxvs.pattern_scenario()
    want = dict(PAPER_SHAPES)
    items = list(want.items())
    i = [k for k, _ in items].index("xi_d") + 1
    want = dict(items[:i] + [("pattern.offsets", (4, 2)), ("pattern.xi_d", (4, 2))] + items[i:])
    assert fields.shapes(pattern) == want and list(fields.shapes(pattern)) == list(want)
    _check_leaves(pattern, want)

    three = jaxvs.three_link_scenario()
    arm = {"plant.l": (3,), "plant.m": (3,), "plant.lc": (3,), "plant.I": (3,),
           "plant.gravity": (), "plant.payload": (), "plant.payload_step": (),
           "plant.payload_time": (), "plant.friction_viscous": (3,),
           "plant.friction_coulomb": (3,), "controller.K": (3, 3), "controller.Gamma": (9, 9),
           "controller.L": (9, 9), "controller.theta_hat0": (9,), "q0": (3,), "dq0": (3,),
           "actuator.tau_max": (3,), "pattern.offsets": (2, 2), "pattern.xi_d": (2, 2)}
    want = {**{k: v for k, v in PAPER_SHAPES.items() if not k.startswith("plant.")}, **arm}
    got = fields.shapes(three)
    assert got == want
    _check_leaves(three, got)


class _PD(jaxvs.Controller):
    """A user law without a SHAPES table: its leaves' shapes are their own."""

    Kp: jax.Array = np.array([50.0, 20.0])
    Kd: float = 5.0

    def torque(self, obs, state):
        return self.Kp * obs.e[:2] - self.Kd * obs.dq


def test_shapes_drop_the_batch_axes():
    """With batch axes (three runs), the shapes are one run's: from the kinds' tables, and for
    a user law without a table its leaves' shapes less the batch axes."""
    sc = jaxvs.paper_scenario(controller=_PD())
    assert fields.shapes(sc)["controller.Kp"] == (2,) and fields.shapes(sc)["controller.Kd"] == ()
    batch = sc.replace(q0=np.tile(sc.q0, (3, 1)), plant=sc.plant.replace(m1=np.ones(3)),
                       controller=_PD(Kp=np.ones((3, 2)), Kd=np.ones(3)))
    assert fields.batch_ndim(batch) == 1
    got = fields.shapes(batch)
    assert got["q0"] == (2,) and got["plant.m1"] == () and got["controller.Kp"] == (2,)
    assert got["controller.Kd"] == ()


@pytest.mark.parametrize("name,want", [
    ("gains.K", ("controller.K", None)), ("gains.Lambda", ("controller.Lambda", None)),
    ("gains.Gamma", ("controller.Gamma", None)), ("gains.L", ("controller.L", None)),
    ("theta_hat0", ("controller.theta_hat0", None)), ("K[1]", ("controller.K", 1)),
    ("Lambda", ("controller.Lambda", None)), ("Mm", ("gains.Mm", None)),
    ("b1", ("gains.b1", None)), ("gains.Kk[0]", ("gains.Kk", 0)),
    ("controller.Kp", ("controller.Kp", None)), ("plant.m[2]", ("plant.m", 2)),
    (" q0[1] ", ("q0", 1)), ("obstacle.normal", ("obstacle.normal", None)),
])
def test_split_resolves_the_aliases(name, want):
    assert fields.split(name) == want
    assert fields.canonical(name.strip().split("[")[0]) == want[0]


@pytest.mark.parametrize("bad", ["K[", "plant..m1[x]", "1K", "K[-1]", ""])
def test_split_refuses_a_malformed_name(bad):
    with pytest.raises(ValueError, match="malformed field name"):
        fields.split(bad)


def test_get_and_set_leaf_through_the_aliases():
    sc = jaxvs.paper_scenario()
    assert fields.get(sc, "gains.K") is sc.controller.K
    assert fields.get(sc, "theta_hat0") is sc.controller.theta_hat0
    assert fields.get(sc, "Kk") is sc.gains.Kk
    k = 80.0 * np.eye(2)
    for name in ("gains.K", "K", "controller.K"):
        new = fields.set_leaf(sc, name, k)
        assert new.controller.K is k and new.gains is sc.gains
    th = np.ones(7)
    assert fields.set_leaf(sc, "theta_hat0", th).controller.theta_hat0 is th
    assert fields.set_leaf(sc, "path.center", np.zeros(2)).path.center.tolist() == [0.0, 0.0]
    assert fields.canonical("plant.m1") == "plant.m1"
    assert fields.ALIASES["gains.K"] == "controller.K"


# --- the law's state --------------------------------------------------------------------------

def _state(controller):
    z = np.zeros(2)
    return closed_loop.State(q=np.array([0.5, 0.8]), dq=z, controller=controller, z=z, dz=z,
                             xi_o=z, dxi_o=z)


def test_state_theta_hat_is_the_laws_estimate():
    th = np.arange(1.0, 8.0)
    x = _state(jaxvs.AdaptiveState(theta_hat=th))
    assert x.theta_hat is th is x.controller.theta_hat
    with pytest.raises(AttributeError, match=r"^this law's state \(tuple\) has no theta_hat: "
                                             r"State\.controller is the law's own state$"):
        _state(()).theta_hat


def test_ibvs_has_no_state():
    sc = jaxvs.baselines.ibvs(jaxvs.paper_scenario(dtype="float64"))
    assert isinstance(sc.controller, jaxvs.IBVS)
    x0 = closed_loop.initial_state(closed_loop.derive(sc), sc)
    assert x0.controller == () and x0.stacked().controller == ()
    with pytest.raises(AttributeError, match="has no theta_hat"):
        x0.stacked().theta_hat


def test_state_views_convert_the_paper_laws_state_without_the_law():
    """State.stacked() / unstacked() without the law convert the paper's state too (as with
    the law): the vector view holds theta_hat as one (7,) array, the component view as a
    7-tuple. (They left the law's state as it was, a 7-tuple in the vector view.)"""
    sc = jaxvs.paper_scenario(dtype="float64")
    x0 = closed_loop.initial_state(closed_loop.derive(sc), sc)
    assert isinstance(x0.controller.theta_hat, tuple) and len(x0.controller.theta_hat) == 7
    v = x0.stacked()
    assert isinstance(v.theta_hat, jax.Array) and v.theta_hat.shape == (7,)
    np.testing.assert_array_equal(v.theta_hat, sc.controller.theta_hat0)
    np.testing.assert_array_equal(x0.stacked(sc.controller).theta_hat, v.theta_hat)
    u = _state(jaxvs.AdaptiveState(np.arange(7.0))).unstacked()
    assert isinstance(u.controller.theta_hat, tuple) and len(u.controller.theta_hat) == 7
    assert jax.tree_util.tree_structure(u) == jax.tree_util.tree_structure(
        _state(jaxvs.AdaptiveState(np.arange(7.0))).unstacked(sc.controller))
    np.testing.assert_array_equal(u.stacked().theta_hat, np.arange(7.0))
    np.testing.assert_array_equal(v.flat(), jnp.concatenate([v.q, v.dq, v.theta_hat, v.z, v.dz,
                                                             v.xi_o, v.dxi_o]))


# --- the law's gains --------------------------------------------------------------------------

@pytest.mark.parametrize("name", ["K", "Lambda", "Gamma", "L"])
def test_gains_refuse_the_laws_gains_naming_the_controller(name):
    msg = (rf"^Gains has no field {name}: the control law's gains are fields of the law, "
           rf"Scenario\.controller \(the paper's: jaxvs\.AdaptiveLaw\({name}=\.\.\.\)\); Gains "
           rf"holds the filters' Mm, Bb, Kk, b0, b1$")
    with pytest.raises(jaxvs.ScenarioError, match=msg):
        jaxvs.Gains(**{name: np.eye(2)})
    with pytest.raises(jaxvs.ScenarioError, match=msg):
        jaxvs.Gains().replace(**{name: np.eye(2)})
    assert name in {f for f in jaxvs.AdaptiveLaw.SHAPES}


def test_records_name_the_kinds():
    d = jaxvs.sim.scenario.scenario_to_dict(jaxvs.wall_scenario())
    assert d["path.kind"] == "line" and d["obstacle.kind"] == "wall"
    assert d["controller.kind"] == "jaxvs.control.paper.AdaptiveLaw"
    assert "controller.K" in d and "gains.K" not in d
    d = jaxvs.sim.scenario.scenario_to_dict(jaxvs.baselines.ibvs(jaxvs.paper_scenario()))
    assert d["path.kind"] == "circle" and d["obstacle.kind"] == "circle"
    assert d["controller.kind"] == "jaxvs.control.ibvs.IBVS"


def test_start_det_rel_is_the_loops_measure_at_the_start():
    """The start check's Jacobian measure uses the pattern's points on the paper's arm too:
    validation.start_det_rel equals the det_rel the loop records at the initial state (rhs,
    the pattern's least-squares law), not the single point's measure."""
    from jaxvs.sim.validation import start_det_rel

    sc = jaxvs.pattern_scenario(dtype="float64")
    P = closed_loop.derive(sc)
    _, out = closed_loop.rhs(P, closed_loop.initial_state(P, sc), 0.0)
    got = float(start_det_rel(sc))
    np.testing.assert_allclose(got, float(out.det_rel), rtol=1e-12)
    one = float(start_det_rel(sc.replace(pattern=None)))
    assert abs(got - one) > 1e-3 * abs(one), (got, one)
