"""Camera in hand (docs/model.md §3): closed-form Jacobians against autodiff and finite differences.

Central differences with step h have truncation error O(h²) and rounding O(eps/h); with
h = 1e-6 in float64 both are below ~1e-8 relative, hence the 1e-7 tolerance.
"""

import jax
import numpy as np
import pytest

from jaxvs import Camera, Plant

from jaxvs.model import camera

FD_RTOL = 1e-7
H = 1e-6


def central(f, x, dx):
    return (np.asarray(f(x + H * dx)) - np.asarray(f(x - H * dx))) / (2 * H)


@pytest.fixture
def setup():
    rng = np.random.default_rng(1)
    q = np.radians([30.0, 45.0]) + rng.normal(0, 0.3, 2)
    return Plant(), Camera(), q, np.array([0.62, -0.41]), rng


def test_jacobian_against_finite_differences_and_autodiff(setup):
    plant, cam, q, so, _ = setup
    j = np.asarray(camera.image_jacobian(plant, cam, q, so))
    fd = np.stack([central(lambda x: camera.project(plant, cam, x, so), q, e) for e in np.eye(2)],
                  -1)
    np.testing.assert_allclose(j, fd, rtol=FD_RTOL, atol=FD_RTOL * np.abs(j).max())
    ad = np.asarray(jax.jacfwd(lambda x: camera.project(plant, cam, x, so))(q))
    np.testing.assert_allclose(j, ad, rtol=1e-12, atol=1e-9)


def test_object_jacobian_against_finite_differences(setup):
    plant, cam, q, so, _ = setup
    jo = np.asarray(camera.object_jacobian(cam, q))
    fd = np.stack([central(lambda s: camera.project(plant, cam, q, s), so, e) for e in np.eye(2)],
                  -1)
    np.testing.assert_allclose(jo, fd, rtol=FD_RTOL, atol=FD_RTOL * np.abs(jo).max())


def test_jacobian_rates_against_finite_differences_in_time(setup):
    """J' and J_o' are d/dt of J(q + q' t, s_o + v t) and J_o(q + q' t) at t = 0."""
    plant, cam, q, so, rng = setup
    dq, v = rng.normal(size=2), rng.normal(size=2) * 0.2
    jd = np.asarray(camera.image_jacobian_rate(plant, cam, q, dq, so, v))
    fd = central(lambda t: camera.image_jacobian(plant, cam, q + t * dq, so + t * v), 0.0, 1.0)
    np.testing.assert_allclose(jd, fd, rtol=FD_RTOL, atol=FD_RTOL * np.abs(jd).max())
    jod = np.asarray(camera.object_jacobian_rate(cam, q, dq))
    fd = central(lambda t: camera.object_jacobian(cam, q + t * dq), 0.0, 1.0)
    np.testing.assert_allclose(jod, fd, rtol=FD_RTOL, atol=FD_RTOL * np.abs(jod).max())


def test_image_velocity_is_eq7(setup):
    """xi' = J q' + J_o v_o (eq. 7) along a straight motion."""
    plant, cam, q, so, rng = setup
    dq, v = rng.normal(size=2), rng.normal(size=2) * 0.2
    lhs = central(lambda t: camera.project(plant, cam, q + t * dq, so + t * v), 0.0, 1.0)
    rhs = (np.asarray(camera.image_jacobian(plant, cam, q, so)) @ dq
           + np.asarray(camera.object_jacobian(cam, q)) @ v)
    np.testing.assert_allclose(lhs, rhs, rtol=FD_RTOL, atol=FD_RTOL * np.abs(rhs).max())


def test_reconstruction_inverts_projection(setup):
    plant, cam, q, so, _ = setup
    xi = camera.project(plant, cam, q, so)
    np.testing.assert_allclose(camera.reconstruct_object(plant, cam, q, xi), so, rtol=1e-12)


def test_jacobian_is_singular_at_q2_zero_when_centred():
    """At xi = 0, det J = k_c² l1 l2 sin q2 (docs/model.md §3)."""
    plant, cam = Plant(), Camera()
    for q2 in (0.3, 1.2, -2.0, 0.0):
        q = np.array([0.5, q2])
        so = np.asarray(camera.end_effector(plant, q))  # object straight below the camera
        det = np.linalg.det(np.asarray(camera.image_jacobian(plant, cam, q, so)))
        np.testing.assert_allclose(det, cam.kc**2 * plant.l1 * plant.l2 * np.sin(q2),
                                   atol=1e-9 * cam.kc**2)
