"""Robot dynamics identities (docs/model.md §2, paper Properties 3.1 and 3.2), in float64.

Tolerances: these are algebraic identities evaluated in float64 on O(1)–O(100) quantities, so
they hold to a few ulps; 1e-12 relative leaves room for rounding only.
"""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxvs import Plant

from jaxvs.model import dynamics

RTOL = 1e-12


def random_plant(rng):
    f = lambda v: v * rng.uniform(0.5, 1.5)  # noqa: E731
    return Plant(m1=f(23.9), m2=f(4.44), lc1=f(0.091), lc2=f(0.105), I1=f(1.27), I2=f(0.24),
                 payload=rng.uniform(0, 2.0))


@pytest.mark.parametrize("seed", range(5))
def test_hdot_minus_2c_is_skew(seed):
    """Property 3.1: z^T (H' - 2C) z = 0, with H' the time derivative along q'."""
    rng = np.random.default_rng(seed)
    plant = random_plant(rng)
    for _ in range(10):
        q, dq = rng.uniform(-np.pi, np.pi, 2), rng.uniform(-3, 3, 2)
        _, hdot = jax.jvp(lambda q: dynamics.inertia(plant, q), (q,), (dq,))
        n = np.asarray(hdot - 2 * dynamics.coriolis(plant, q, dq))
        scale = np.abs(hdot).max() + 1e-300
        np.testing.assert_allclose(n + n.T, 0, atol=RTOL * scale * 10)


@pytest.mark.parametrize("seed", range(5))
def test_regressor_is_linear_parametrisation(seed):
    """Property 3.2: Y(q, q', qa, qb) theta = H qa + C qb + g for random inputs."""
    rng = np.random.default_rng(seed)
    plant = random_plant(rng)
    theta = dynamics.theta_from_plant(plant)
    q, dq, qa, qb = (rng.uniform(-3, 3, 2) for _ in range(4))
    y = dynamics.regressor(plant, q, dq, qa, qb)
    assert y.shape == (2, 7)
    lhs = y @ theta
    rhs = (dynamics.inertia(plant, q) @ qa + dynamics.coriolis(plant, q, dq) @ qb
           + dynamics.gravity(plant, q))
    np.testing.assert_allclose(lhs, rhs, rtol=RTOL, atol=RTOL * np.abs(rhs).max())
    np.testing.assert_array_equal(y[:, 0], y[:, 5])  # m1 lc1² and I1 enter only as a sum


def test_matrices_match_the_paper_entries():
    """H, C, g entries written out as in Sec. 6 of the paper (no payload)."""
    p = Plant()
    q, dq = np.array([0.3, -1.1]), np.array([0.7, -0.4])
    c2, s2 = np.cos(q[1]), np.sin(q[1])
    h11 = p.m1 * p.lc1**2 + p.m2 * (p.l1**2 + p.lc2**2 + 2 * p.l1 * p.lc2 * c2) + p.I1 + p.I2
    h12 = p.m2 * (p.lc2**2 + p.l1 * p.lc2 * c2) + p.I2
    h22 = p.m2 * p.lc2**2 + p.I2
    h = p.m2 * p.l1 * p.lc2 * s2
    g = p.gravity
    g1 = (p.m1 * p.lc1 + p.m2 * p.l1) * g * np.sin(q[0]) + p.m2 * p.lc2 * g * np.sin(q.sum())
    g2 = p.m2 * p.lc2 * g * np.sin(q.sum())
    np.testing.assert_allclose(dynamics.inertia(p, q), [[h11, h12], [h12, h22]], rtol=RTOL)
    np.testing.assert_allclose(dynamics.coriolis(p, q, dq),
                               [[-h * dq[1], -h * dq.sum()], [h * dq[0], 0]], rtol=RTOL)
    np.testing.assert_allclose(dynamics.gravity(p, q), [g1, g2], rtol=RTOL)


def test_inertia_is_symmetric_positive_definite():
    rng = np.random.default_rng(0)
    qs = rng.uniform(-np.pi, np.pi, (100, 2))
    h = np.asarray(dynamics.inertia(Plant(), qs))
    np.testing.assert_allclose(h, np.swapaxes(h, -1, -2))
    assert np.linalg.eigvalsh(h).min() > 0


def test_payload_is_a_point_mass_at_the_tip():
    """A tip payload changes H like a point mass at distance l2 from joint 2."""
    base, mp = Plant(), 1.7
    q = np.array([0.4, 0.9])
    loaded = dynamics.inertia(base.replace(payload=mp), q)
    # Point mass at the tip: its Jacobian-based inertia is J_tip^T mp J_tip.
    l1, l2 = base.l1, base.l2
    jt = np.array([[l1 * np.cos(q[0]) + l2 * np.cos(q.sum()), l2 * np.cos(q.sum())],
                   [l1 * np.sin(q[0]) + l2 * np.sin(q.sum()), l2 * np.sin(q.sum())]])
    np.testing.assert_allclose(loaded, dynamics.inertia(base, q) + mp * jt.T @ jt, rtol=1e-12)


def test_forward_dynamics_inverts_the_equation_of_motion():
    p, rng = Plant(), np.random.default_rng(3)
    q, dq, tau = rng.normal(size=2), rng.normal(size=2), rng.normal(size=2) * 20
    ddq = dynamics.forward_dynamics(p, q, dq, tau)
    back = (dynamics.inertia(p, q) @ ddq + dynamics.coriolis(p, q, dq) @ dq
            + dynamics.gravity(p, q))
    np.testing.assert_allclose(back, tau, rtol=1e-12, atol=1e-12)
    assert jnp.asarray(ddq).shape == (2,)
