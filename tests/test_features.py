"""More feature points than joints (docs/model.md §10, jaxvs.model.features)."""

import jax
import numpy as np
import pytest

import jaxvs
from jaxvs.model import camera, features
from jaxvs.sim import closed_loop


def _state(sc):
    rng = np.random.default_rng(11)
    theta_hat = jaxvs.AdaptiveState(theta_hat=np.asarray(sc.controller.theta_hat0))
    return closed_loop.State(q=np.radians([31.0, 46.0]), dq=rng.normal(0, 0.3, 2),
                             controller=theta_hat, z=np.array([0.61, -0.43]),
                             dz=np.array([0.1, -0.05]), xi_o=np.array([1.5, -2.0]),
                             dxi_o=np.array([4.0, 2.0])).unstacked()


@pytest.mark.slow
def test_one_point_pattern_is_the_paper_law():
    """m = 1 at the object point with xi_d = 0: the least-squares law (J^T J)^-1 J^T and its
    jvp derivative equal the closed-form square law J^-1 (float64: rounding only, 1e-12)."""
    sc = jaxvs.paper_scenario(dtype="float64", duration=1.0)
    one = sc.replace(pattern=features.Pattern(offsets=np.zeros((1, 2)), xi_d=np.zeros((1, 2)),
                                              m=1))
    x = _state(sc)
    for t in (0.2, 0.9):
        da, oa = closed_loop.rhs(closed_loop.derive(sc), x, t)
        db, ob = closed_loop.rhs(closed_loop.derive(one), x, t)
        for a, b in zip(jax.tree_util.tree_leaves(da), jax.tree_util.tree_leaves(db)):
            np.testing.assert_allclose(b, a, rtol=1e-12, atol=1e-12 * max(1.0, abs(float(a))))
        np.testing.assert_allclose(np.stack(ob.tau), np.stack(oa.tau), rtol=1e-12)
    ra = jaxvs.simulate(sc, save_every=0)
    rb = jaxvs.simulate(one, save_every=0)
    np.testing.assert_allclose(np.asarray(rb.final.flat()), np.asarray(ra.final.flat()),
                               rtol=1e-9, atol=1e-9)


def test_point_jacobian_rows_against_finite_differences():
    """Each point's rows of the stacked J are the square-case J at that point's image."""
    plant, cam = jaxvs.Plant(), jaxvs.Camera()
    q, s_o = np.radians([30.0, 45.0]), np.array([0.6, -0.45])
    pat = features.square_pattern(jaxvs.paper_scenario(), side=0.04)
    h = 1e-6
    for d in pat.offsets:
        J = np.asarray(camera.image_jacobian(plant, cam, q, s_o + d))
        fd = np.stack([(np.asarray(camera.project(plant, cam, q + h * e, s_o + d))
                        - np.asarray(camera.project(plant, cam, q - h * e, s_o + d))) / (2 * h)
                       for e in np.eye(2)], -1)
        np.testing.assert_allclose(J, fd, rtol=1e-7, atol=1e-7 * np.abs(J).max())


@pytest.mark.slow
def test_square_pattern_run():
    """Four points, 4 cm square: a 2-link arm cannot zero all 8 errors while it tracks. The
    residual is the pattern's rotation in the image (the camera turns with phi = q1 + q2 as
    the arm follows the circle; the desired images are those at phi(0)): the RMS error stays
    bounded (observed max 20.5 px after 2 s, from 116 px) and follows |phi - phi(0)|
    (correlation observed 0.97)."""
    sc = jaxvs.paper_scenario(dtype="float64", duration=10.0)
    sq = sc.replace(pattern=features.square_pattern(sc))
    r = jaxvs.simulate(sq, save_every=100)
    assert int(r.metrics.status) == 0
    e = np.linalg.norm(np.asarray(r.xi_err), axis=-1)
    t = np.asarray(r.t)
    assert e[0] > 100 and float(r.metrics.max_err) < 25.0
    dphi = np.abs(np.asarray(r.q).sum(-1) - float(np.sum(sc.q0)))
    late = t >= 2.0
    assert np.corrcoef(e[late], dphi[late])[0, 1] > 0.9
    x0 = closed_loop.initial_state(closed_loop.derive(sq), sq).stacked()
    np.testing.assert_allclose(x0.z, np.asarray(sc.path.center) + [0.2, 0.0], rtol=1e-12)
