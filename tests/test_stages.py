"""Each stage of the closed loop on its own (docs/model.md §3–§7), against its vector form or
an independent formula, and the right-hand side against the public functions chained by hand.

All in float64 on O(1)–O(1e4) quantities: the closed forms and the dense-matrix formulas differ
only by rounding, so 1e-10 relative leaves room for rounding and catches any wrong term.
"""

import jax.numpy as jnp
import numpy as np
import pytest

import jaxvs
from jaxvs.model import adaptation, camera, controller, dynamics, filters, impedance, target
from jaxvs.sim import closed_loop

RTOL = 1e-10


@pytest.fixture
def state():
    rng = np.random.default_rng(7)
    return dict(q=np.radians([30.0, 45.0]) + rng.normal(0, 0.2, 2), dq=rng.normal(0, 0.5, 2),
                s_o=np.array([0.62, -0.41]), v=rng.normal(0, 0.2, 2), dv=rng.normal(0, 0.2, 2),
                xi_o=rng.normal(0, 5, 2), dxi_o=rng.normal(0, 20, 2),
                ddxi_o=rng.normal(0, 100, 2), theta_hat=rng.uniform(0.05, 2.0, 7))


def test_reference_rates_against_the_matrix_form(state):
    """qr' = J^-1 (xi_o' - J_o v + Lambda e) and qr'' = J^-1 (xi_o'' - J_o' v - J_o v' +
    Lambda e'^ - J' qr') with J, J_o, J', J_o' from jaxvs.model.camera and a dense solve (eq.
    14-17)."""
    pl, cam, s = jaxvs.Plant(), jaxvs.Camera(), state
    lam = np.array([[15.0, 2.0], [1.0, 12.0]])
    law = jaxvs.AdaptiveLaw(Lambda=lam)
    xi = camera.project(pl, cam, s["q"], s["s_o"])
    e = s["xi_o"] - xi
    dqr, ddqr = controller.reference_rates(law, pl, cam, s["q"], s["dq"], xi, s["xi_o"],
                                           s["dxi_o"], s["ddxi_o"], s["v"], s["dv"])
    J = camera.image_jacobian(pl, cam, s["q"], s["s_o"])
    Jo = camera.object_jacobian(cam, s["q"])
    want1 = jnp.linalg.solve(J, s["dxi_o"] - Jo @ s["v"] + lam @ e)
    de_hat = s["dxi_o"] - J @ s["dq"] - Jo @ s["v"]
    dJ = camera.image_jacobian_rate(pl, cam, s["q"], s["dq"], s["s_o"], s["v"])
    dJo = camera.object_jacobian_rate(cam, s["q"], s["dq"])
    want2 = jnp.linalg.solve(J, s["ddxi_o"] - dJo @ s["v"] - Jo @ s["dv"] + lam @ de_hat
                             - dJ @ want1)
    np.testing.assert_allclose(dqr, want1, rtol=RTOL)
    np.testing.assert_allclose(ddqr, want2, rtol=RTOL)


def test_torque_against_the_regressor(state):
    """tau = K (qr' - q') + Y(q, q', qr'', qr') theta^ (eq. 15) with the dense regressor."""
    pl, s = jaxvs.Plant(), state
    K = np.array([[100.0, 5.0], [3.0, 80.0]])
    law = jaxvs.AdaptiveLaw(K=K)
    dqr, ddqr = np.array([0.3, -0.2]), np.array([1.5, 0.7])
    tau = controller.torque(law, pl, s["q"], s["dq"], dqr, ddqr, s["theta_hat"])
    Y = dynamics.regressor(pl, s["q"], s["dq"], ddqr, dqr)
    np.testing.assert_allclose(tau, K @ (dqr - s["dq"]) + Y @ s["theta_hat"], rtol=RTOL)


def test_adaptation_against_the_dense_law(state):
    """theta^' = Gamma Y^T nu' - L theta^ (eq. 18) with full (non-diagonal) Gamma and L."""
    pl, s = jaxvs.Plant(), state
    rng = np.random.default_rng(3)
    A = rng.normal(size=(7, 7))
    law = jaxvs.AdaptiveLaw(Gamma=A @ A.T + np.eye(7), L=0.01 * (A.T @ A))
    dqr, ddqr = np.array([0.3, -0.2]), np.array([1.5, 0.7])
    rate = adaptation.adaptation_rate(law, pl, s["q"], s["dq"], dqr, ddqr, s["theta_hat"])
    Y = np.asarray(dynamics.regressor(pl, s["q"], s["dq"], ddqr, dqr))
    want = law.Gamma @ Y.T @ (dqr - s["dq"]) - law.L @ s["theta_hat"]
    np.testing.assert_allclose(rate, want, rtol=RTOL, atol=RTOL * np.abs(want).max())


@pytest.mark.parametrize("mode", ["refractory", "attractive", "off"])
def test_fictitious_force_against_eq1(mode):
    obs = jaxvs.Obstacle(center=np.array([0.67, -0.6]), radius=0.03)
    for p in (np.array([0.70, -0.55]), np.array([0.4, -0.2])):
        d = obs.center - p
        dist = np.linalg.norm(d) - obs.radius
        on = mode == "attractive" or (mode == "refractory" and dist < obs.r)
        want = obs.stiffness * (dist - obs.r) * d / np.linalg.norm(d) if on else np.zeros(2)
        np.testing.assert_allclose(impedance.fictitious_force(obs, mode, p), want, rtol=RTOL,
                                   atol=1e-14)


def test_reconstruction_inverts_the_projection(state):
    pl, cam, s = jaxvs.Plant(), jaxvs.Camera(), state
    xi = camera.project(pl, cam, s["q"], s["s_o"])
    np.testing.assert_allclose(camera.reconstruct_object(pl, cam, s["q"], xi), s["s_o"],
                               rtol=RTOL)


def test_filters_and_path():
    assert filters.velocity_filter_accel(4e4, 400.0, 1.0, 0.5, 0.1) == 4e4 * 0.5 - 400.0 * 0.1
    np.testing.assert_allclose(filters.velocity_filter_poles(4e4, 400.0), [-200.0, -200.0])
    assert impedance.impedance_accel(0.01, 1.0, 30.0, 2.0, 0.1, 3.0) == (-2.0 - 3.0 - 3.0) / 0.01
    path = target.CirclePath(center=np.array([0.5, -0.45]), radius=0.2, omega=1.05, phase=0.3)
    t = 1.7
    np.testing.assert_allclose(target.position(path, t), path.center + 0.2 * np.array(
        [np.cos(1.05 * t + 0.3), np.sin(1.05 * t + 0.3)]), rtol=RTOL)


def test_rhs_is_the_public_stages_chained(state):
    """rhs at a state equals camera → filter → force → impedance → controller → adaptation →
    plant composed from the public vector functions (docs/model.md §8)."""
    sc = jaxvs.paper_scenario(dtype="float64", camera_model=jaxvs.Camera(depth=0.52))
    s = state
    params = closed_loop.derive(sc)
    law = sc.controller
    x = closed_loop.State(q=s["q"], dq=s["dq"],
                          controller=jaxvs.AdaptiveState(theta_hat=s["theta_hat"]),
                          z=np.array([0.6, -0.4]), dz=s["v"], xi_o=s["xi_o"],
                          dxi_o=s["dxi_o"]).unstacked(law)
    t = 0.8
    dx, out = closed_loop.rhs(params, x, t)
    dx = dx.stacked(law)
    pl, cam, cam_hat, g = sc.plant, sc.camera, sc.camera_model, sc.gains
    s_o = target.position(sc.path, t)
    xi = camera.project(pl, cam, s["q"], s_o)
    np.testing.assert_allclose(out.xi, xi, rtol=RTOL)
    s_meas = camera.reconstruct_object(pl, cam_hat, s["q"], xi)
    ddz = filters.velocity_filter_accel(g.b0, g.b1, s_meas, np.array([0.6, -0.4]), s["v"])
    np.testing.assert_allclose(dx.dz, ddz, rtol=RTOL)
    F = impedance.fictitious_force(sc.obstacle, sc.force_mode, camera.end_effector(pl, s["q"]))
    F_img = camera.object_jacobian(cam_hat, s["q"]) @ F
    ddxo = impedance.impedance_accel(g.Mm, g.Bb, g.Kk, F_img, s["xi_o"], s["dxi_o"])
    np.testing.assert_allclose(dx.dxi_o, ddxo, rtol=RTOL, atol=1e-9)
    dqr, ddqr = controller.reference_rates(law, pl, cam_hat, s["q"], s["dq"], xi, s["xi_o"],
                                           s["dxi_o"], ddxo, s["v"], ddz)
    tau = controller.torque(law, pl, s["q"], s["dq"], dqr, ddqr, s["theta_hat"])
    np.testing.assert_allclose(out.tau, tau, rtol=RTOL)
    dth = adaptation.adaptation_rate(law, pl, s["q"], s["dq"], dqr, ddqr, s["theta_hat"])
    np.testing.assert_allclose(dx.theta_hat, dth, rtol=RTOL, atol=1e-12)
    np.testing.assert_allclose(dx.dq, dynamics.forward_dynamics(pl, s["q"], s["dq"], tau),
                               rtol=RTOL)
    np.testing.assert_allclose(dx.q, s["dq"], rtol=0)


def test_filter_starts_at_the_measured_object_under_calibration_error():
    """z(0) is the object reconstructed from the first image with the controller's camera
    model (docs/model.md §4), not the true s_o(0): with a 10 % depth error it is off by
    10 % of the camera-to-object offset."""
    model = jaxvs.Camera(depth=0.55)
    sc = jaxvs.paper_scenario(dtype="float64", camera_model=model)
    x0 = closed_loop.initial_state(closed_loop.derive(sc), sc).stacked()
    p = camera.end_effector(sc.plant, sc.q0)
    s_o = target.position(sc.path, 0.0)
    # xi = k R^T (s_o - p) with the true k; reconstruction divides by the model's k_hat.
    want = p + (s_o - p) * float(sc.camera.kc) / float(model.kc)
    np.testing.assert_allclose(x0.z, want, rtol=1e-12)
    assert np.linalg.norm(np.asarray(x0.z) - s_o) > 1e-3
    exact = closed_loop.initial_state(closed_loop.derive(jaxvs.paper_scenario(dtype="float64")),
                                      jaxvs.paper_scenario(dtype="float64")).stacked()
    np.testing.assert_allclose(exact.z, s_o, rtol=1e-12)
    np.testing.assert_array_equal(x0.dz, [0.0, 0.0])
