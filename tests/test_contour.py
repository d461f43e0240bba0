"""Contour tracking with the attractive force (docs/model.md §5, jaxvs.contour_scenario)."""

import numpy as np
import pytest

import jaxvs


@pytest.mark.slow
def test_attractive_force_holds_the_end_effector_near_the_contour():
    """The object moves 8 cm from a 0.12 m obstacle's surface; the attractive force pulls the
    end effector to r = 0.1 m. At the impedance filter's static equilibrium the end effector
    sits at a' = a + (r - a) k / (k + K_k) = 0.08 + 0.02 * 300 / 330 = 0.09818 m from the
    surface: the run holds it there within 0.5 mm after the 2 s transient (observed 0.0981 to
    0.0983 m); without the force it follows the object at 0.080 m (within 1 mm, the visual
    servo's own tracking error: observed 0.0791 to 0.0810 m)."""
    sc = jaxvs.contour_scenario(dtype="float64", duration=8.0)
    expected = 0.08 + 0.02 * 300.0 / 330.0
    for mode, want, tol in (("attractive", expected, 5e-4), ("off", 0.08, 1.5e-3)):
        r = jaxvs.simulate(sc.replace(force_mode=mode), save_every=50)
        assert int(r.metrics.status) == 0
        d, t = np.asarray(r.clearance), np.asarray(r.t)
        np.testing.assert_allclose(d[t >= 2.0], want, atol=tol)
    np.testing.assert_allclose(jaxvs.model.camera.end_effector(sc.plant, sc.q0), [0.72, -0.45],
                               atol=1e-12)


# --- a straight wall (jaxvs.Wall) and an object moving along it (jaxvs.LinePath) -------------

def test_wall_distance_and_direction_against_hand_computation():
    """Wall through c = (0.2, -0.5) with the (non-unit) normal (3, 4): n_hat = (0.6, 0.8).
    At p = (0.5, -0.3): p - c = (0.3, 0.2), |d| = 0.6*0.3 + 0.8*0.2 = 0.34 m; behind the wall
    at p = (0.1, -0.7): |d| = 0.6*(-0.1) + 0.8*(-0.2) = -0.22 m; d_hat = -n_hat = (-0.6, -0.8)
    at both. Eq. 1 with k = 300, r = 0.1: attractive F = 300 (0.34 - 0.1) d_hat = (-43.2,
    -57.6) and 300 (-0.22 - 0.1) d_hat = (57.6, 76.8) (back to the free side); refractory
    F = 0 at 0.34 m, (57.6, 76.8) behind the wall."""
    from jaxvs.model import impedance
    from jaxvs.sim.closed_loop import derive, sense_obstacle
    from jaxvs.model.kinematics import trig

    wall = jaxvs.Wall(center=np.array([0.2, -0.5]), normal=np.array([3.0, 4.0]))
    p = np.array([[0.5, -0.3], [0.1, -0.7]])
    dist, d_hat = impedance.obstacle_distance(wall, p)
    np.testing.assert_allclose(dist, [0.34, -0.22], rtol=1e-12)
    np.testing.assert_allclose(d_hat, [[-0.6, -0.8]] * 2, rtol=1e-12)
    np.testing.assert_allclose(impedance.fictitious_force(wall, "attractive", p),
                               [[-43.2, -57.6], [57.6, 76.8]], rtol=1e-12)
    np.testing.assert_allclose(impedance.fictitious_force(wall, "refractory", p),
                               [[0.0, 0.0], [57.6, 76.8]], rtol=1e-12, atol=1e-13)
    # The closed loop's stage (sense_obstacle) reads the same wall from the scenario.
    sc = jaxvs.wall_scenario(obstacle=wall, dtype="float64")
    q = np.array([0.4, 1.3])
    pe = jaxvs.model.camera.end_effector(sc.plant, q)
    d, _ = sense_obstacle(derive(sc), trig(*q), (pe[0], pe[1]))
    np.testing.assert_allclose(d, 0.6 * (pe[0] - 0.2) + 0.8 * (pe[1] + 0.5), rtol=1e-12)
    # Differentiable: d|d|/dp = n_hat, d|d|/d normal = (I - n n^T)(p - c) / |normal|.
    import jax

    g = jax.grad(lambda pp: impedance.obstacle_distance(wall, pp)[0])(p[0])
    np.testing.assert_allclose(g, [0.6, 0.8], rtol=1e-12)
    gn = jax.grad(lambda n: impedance.obstacle_distance(wall.replace(normal=n), p[0])[0])(
        wall.normal)
    n = np.array([0.6, 0.8])
    np.testing.assert_allclose(gn, (np.eye(2) - np.outer(n, n)) @ [0.3, 0.2] / 5.0, rtol=1e-12)


def test_line_path_position_vmap_and_grad():
    """s_o(t) = c + a sin(omega t + phase) u, u = direction / |direction|."""
    import jax

    from jaxvs.model import target

    path = jaxvs.line_path((0.5, -0.45), (0.0, 2.0), 0.2, omega=1.05, phase=0.3)
    t = 1.7
    np.testing.assert_allclose(target.position(path, t),
                               [0.5, -0.45 + 0.2 * np.sin(1.05 * t + 0.3)], rtol=1e-12)
    amps = np.array([0.1, 0.2, 0.3])
    many = jax.vmap(lambda a: target.position(path.replace(amplitude=a), t))(amps)
    np.testing.assert_allclose(many[:, 1], -0.45 + amps * np.sin(1.05 * t + 0.3), rtol=1e-12)
    dt_ = jax.grad(lambda s: target.position(path, s)[1])(t)
    np.testing.assert_allclose(dt_, 0.2 * 1.05 * np.cos(1.05 * t + 0.3), rtol=1e-12)


@pytest.mark.slow
def test_attractive_force_holds_the_end_effector_near_the_wall():
    """The object moves back and forth along y = -0.45 m, 8 cm from the wall y = -0.53 m.

    Static equilibrium of the impedance filter (contour_scenario, docs/model.md §5) with the
    servo's own normal tracking error delta_n added: K_k (a' - a - delta_n) = k (r - a'), so
    a' = a + (r - a) k / (k + K_k) + delta_n K_k / (k + K_k) = 0.09818 m + delta_n / 11. The
    force-free run measures delta_n: |a' - 0.08| <= 1.5 mm (observed at most 0.96 mm), so with
    the force the distance stays within 1.5 mm / 11 = 0.14 mm of 0.09818 m; the test allows
    0.2 mm (observed at most 0.087 mm, mean 0.037 mm) after the 2 s transient."""
    sc = jaxvs.wall_scenario(dtype="float64", duration=8.0)
    p0 = jaxvs.model.camera.end_effector(sc.plant, sc.q0)
    np.testing.assert_allclose(p0, [0.5, -0.43], atol=1e-12)  # on the contour, r from the wall
    assert isinstance(sc.obstacle, jaxvs.Wall) and isinstance(sc.path, jaxvs.LinePath)
    assert sc.obstacle.KIND == "wall" and sc.path.KIND == "line"
    assert sc.force_mode == "attractive"
    expected = 0.08 + 0.02 * 300.0 / 330.0
    for mode, want, tol in (("attractive", expected, 2e-4), ("off", 0.08, 1.5e-3)):
        r = jaxvs.simulate(sc.replace(force_mode=mode), save_every=50)
        assert int(r.metrics.status) == 0
        d, t = np.asarray(r.clearance), np.asarray(r.t)
        np.testing.assert_allclose(d[t >= 2.0], want, atol=tol)
        # the clearance is the distance to the wall: -0.53 m below the end effector
        np.testing.assert_allclose(d, np.asarray(r.ee)[:, 1] + 0.53, atol=1e-12)
        tg = np.asarray(r.target)
        np.testing.assert_allclose(tg[:, 1], -0.45, atol=1e-12)
        assert tg[:, 0].min() < 0.31 and tg[:, 0].max() > 0.69  # the whole stroke, 0.3-0.7 m


@pytest.mark.slow
def test_each_kind_holds_only_its_own_leaves():
    """A circle obstacle has no normal and a circle path no direction (each kind is its own
    class, so no unused leaf enters the program; a line path has no radius, a wall none
    either), while a wall's normal does change its run."""
    sc = jaxvs.paper_scenario(duration=0.05)
    names = set(jaxvs.sim.fields.shapes(sc))
    assert {"obstacle.center", "obstacle.radius", "path.center", "path.radius"} <= names
    assert not names & {"obstacle.normal", "path.direction", "obstacle.kind", "path.kind"}
    for obj, field in ((sc.obstacle, "normal"), (sc.path, "direction"),
                       (jaxvs.Wall(), "radius"), (jaxvs.LinePath(), "radius")):
        with pytest.raises(TypeError, match=field):
            obj.replace(**{field: np.zeros(2)})
    wall = jaxvs.wall_scenario(duration=0.05)
    assert "obstacle.normal" in jaxvs.sim.fields.shapes(wall)
    tilted = wall.replace(obstacle=wall.obstacle.replace(normal=np.array([0.1, 1.0])))
    assert not np.array_equal(jaxvs.simulate(wall, save_every=0).final.flat(),
                              jaxvs.simulate(tilted, save_every=0).final.flat())
