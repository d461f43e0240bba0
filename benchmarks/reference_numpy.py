"""Plain-NumPy reference implementation of the jaxvs closed loop.

Written from the specification (``docs/model.md`` §2-§8) alone, independently of the ``jaxvs``
package.  It serves two purposes:

* a speed baseline: the vectorised NumPy code a user would write instead of
  the JAX simulator (``simulate_rk4``, ``simulate_scipy``);
* an independent cross-check of the JAX code (``rhs``, ``outputs``).

All image Jacobians are in closed form (derived by hand, checked against
finite differences in the ``__main__`` block).  With ``phi = q1 + q2``,
``k_c = alpha f / Z``, ``S = [[0, -1], [1, 0]]`` (so ``d R^T / d phi = -S R^T``)
and ``R(phi)^T dp/dq = [[l1 cos q2 + l2, l2], [-l1 sin q2, 0]]``:

    xi   = k_c R^T (s_o - p(q))
    J    = -k_c R^T dp/dq - S xi [1, 1]
         = [[xi2 - k_c (l1 cos q2 + l2),  xi2 - k_c l2],
            [k_c l1 sin q2 - xi1,         -xi1        ]]
    J_o  = k_c R^T = k_c [[cos phi, sin phi], [-sin phi, cos phi]]
    J'   = [[xi2' + k_c l1 sin q2 q2',  xi2'],
            [k_c l1 cos q2 q2' - xi1',  -xi1']],   xi' = J q' + J_o v_o_hat
    J_o' = -phi' S J_o = k_c phi' [[-sin phi, cos phi], [-cos phi, -sin phi]]

Internally the state is held "row-major" as an array of shape (19, B) so that
every state component is a contiguous length-B vector; the public functions
take and return the (B, 19) layout of the brief.  Scalar parameters may be
NumPy arrays of shape (B,) (one value per run): everything is written with
broadcasting over the batch.
"""

import time
from types import SimpleNamespace

import numpy as np
from scipy.integrate import solve_ivp

STATE_NAMES = (
    "q1", "q2", "dq1", "dq2",
    "th1", "th2", "th3", "th4", "th5", "th6", "th7",
    "z1", "z2", "dz1", "dz2",
    "xo1", "xo2", "dxo1", "dxo2",
)

FORCE_MODES = ("refractory", "attractive", "off")


def paper_params(**overrides):
    """Parameters of the paper scenario (docs/model.md §2-§8), with optional overrides.

    Values marked [chosen] in docs/model.md: depth Z, circle centre, obstacle radius
    rho, force stiffness k, theta_hat0 = 0.6 theta (all 40 % low).  If
    ``theta_hat0`` is not overridden it is 0.6 * theta_true of the final
    (overridden) physical parameters.
    """
    p = dict(
        # §2 robot (Table I)
        m1=23.9, m2=4.44, lc1=0.091, lc2=0.105, I1=1.27, I2=0.24,
        l1=0.45, l2=0.55, gravity=9.81,
        # §3 camera
        f=0.008, alpha=72727.0, depth=0.5,
        # §4 object path and velocity filter
        center=(0.5, -0.45), radius=0.2, omega=1.05, b0=4e4, b1=400.0,
        # §5 obstacle, fictitious force, impedance filter
        obstacle=(0.67, -0.6), obstacle_radius=0.0, r_act=0.1, k_force=300.0,
        Mm=0.01, Bb=1.0, Kk=30.0, force_mode="refractory",
        # §6 control law, §7 adaptation
        lam=15.0, K=100.0, gamma=0.9, L=0.00025, xi_d=(0.0, 0.0),
    )
    unknown = set(overrides) - set(p) - {"theta_hat0"}
    if unknown:
        raise KeyError(f"unknown parameters: {sorted(unknown)}")
    p.update(overrides)
    if "theta_hat0" not in overrides:
        p["theta_hat0"] = tuple(0.6 * th for th in _theta_entries(p))
    return p


def _theta_entries(p):
    """The 7 entries of theta (docs/model.md §2), each a float or a (B,) array."""
    m1, m2, lc1, lc2 = p["m1"], p["m2"], p["lc1"], p["lc2"]
    return (m1 * lc1 ** 2, m1 * lc1, m2 * lc2 ** 2, m2 * lc2, m2, p["I1"], p["I2"])


def theta_true(p):
    """True parameter vector theta = [m1 lc1², m1 lc1, m2 lc2², m2 lc2, m2, I1, I2] (docs/model.md
    §2).

    Shape (7,) for scalar parameters, (7, B) for per-run parameters.
    """
    return np.stack(np.broadcast_arrays(*_theta_entries(p))).astype(float)


def _consts(p):
    """Precompute the constants the closed loop needs from a parameter dict."""
    m1, m2, lc1, lc2 = p["m1"], p["m2"], p["lc1"], p["lc2"]
    l1, l2, g = p["l1"], p["l2"], p["gravity"]
    I1, I2 = p["I1"], p["I2"]
    if p["force_mode"] not in FORCE_MODES:
        raise ValueError(f"force_mode must be one of {FORCE_MODES}")
    return SimpleNamespace(
        l1=l1, l2=l2, g=g,
        # true dynamics (docs/model.md §2): H11 = h11 + 2 hk cos q2, H12 = h12 + hk cos q2
        h11=m1 * lc1 ** 2 + m2 * (l1 ** 2 + lc2 ** 2) + I1 + I2,
        h12=m2 * lc2 ** 2 + I2,
        h22=m2 * lc2 ** 2 + I2,
        hk=m2 * l1 * lc2,
        g1=(m1 * lc1 + m2 * l1) * g,
        g12=m2 * lc2 * g,
        kc=p["alpha"] * p["f"] / p["depth"],
        cx=p["center"][0], cy=p["center"][1], rd=p["radius"], omega=p["omega"],
        b0=p["b0"], b1=p["b1"],
        ox=p["obstacle"][0], oy=p["obstacle"][1], rho=p["obstacle_radius"],
        r=p["r_act"], k=p["k_force"], mode=p["force_mode"],
        Mm=p["Mm"], Bb=p["Bb"], Kk=p["Kk"],
        lam=p["lam"], K=p["K"], gamma=p["gamma"], L=p["L"],
        xd1=p["xi_d"][0], xd2=p["xi_d"][1],
    )


def initial_state(p, batch=1):
    """Initial state (docs/model.md §8), shape (batch, 19).

    q = (30°, 45°), q' = 0, theta_hat = theta_hat0, z' = 0, xi_o = xi_o' = 0,
    and (docs/model.md §4, revision 2) z = the object position reconstructed from the
    first image, p(q) + R(phi) xi(0) / k_c.
    """
    x = np.zeros((19, batch))
    q1, q2 = np.deg2rad(30.0), np.deg2rad(45.0)
    x[0], x[1] = q1, q2
    for j, th in enumerate(p["theta_hat0"]):
        x[4 + j] = th
    kc = p["alpha"] * p["f"] / p["depth"]
    phi = q1 + q2
    ex = p["l1"] * np.sin(q1) + p["l2"] * np.sin(phi)
    ey = -p["l1"] * np.cos(q1) - p["l2"] * np.cos(phi)
    sx, sy = p["center"][0] + p["radius"], p["center"][1]
    xi1 = kc * (np.cos(phi) * (sx - ex) + np.sin(phi) * (sy - ey))
    xi2 = kc * (-np.sin(phi) * (sx - ex) + np.cos(phi) * (sy - ey))
    x[11] = ex + (np.cos(phi) * xi1 - np.sin(phi) * xi2) / kc
    x[12] = ey + (np.sin(phi) * xi1 + np.cos(phi) * xi2) / kc
    return x.T.copy()


# ---------------------------------------------------------------------------
# building blocks; 2x2 matrices are tuples (M11, M12, M21, M22) of arrays
# ---------------------------------------------------------------------------

def _mv(M, v1, v2):
    """2x2 matrix times vector."""
    return M[0] * v1 + M[1] * v2, M[2] * v1 + M[3] * v2


def _solve(M, w1, w2):
    """Solve M x = w for a 2x2 matrix M (Cramer's rule)."""
    det = M[0] * M[3] - M[1] * M[2]
    return (M[3] * w1 - M[1] * w2) / det, (M[0] * w2 - M[2] * w1) / det


def _kinematics(q1, q2, l1, l2):
    """Trigonometric terms and end-effector (camera) position p(q) (docs/model.md §1)."""
    s1, c1 = np.sin(q1), np.cos(q1)
    s2, c2 = np.sin(q2), np.cos(q2)
    s12 = s1 * c2 + c1 * s2
    c12 = c1 * c2 - s1 * s2
    p1 = l1 * s1 + l2 * s12
    p2 = -l1 * c1 - l2 * c12
    return s1, c1, s2, c2, s12, c12, p1, p2


def _camera(kin, so1, so2, dq1, dq2, v1, v2, kc, l1, l2):
    """Image and image Jacobians in closed form (docs/model.md §3, paper eq. 5-7).

    Returns ``xi, J, J_o, J', J_o'`` where the derivatives are total time
    derivatives along (q', v) with v = v_o_hat standing in for s_o'.
    """
    _, _, s2, c2, s12, c12, p1, p2 = kin
    r1, r2 = so1 - p1, so2 - p2
    jc, js = kc * c12, kc * s12
    Jo = (jc, js, -js, jc)
    xi1, xi2 = _mv(Jo, r1, r2)
    kl1s2 = kc * l1 * s2
    J = (xi2 - kc * (l1 * c2 + l2), xi2 - kc * l2, kl1s2 - xi1, -xi1)
    dxi1 = J[0] * dq1 + J[1] * dq2 + jc * v1 + js * v2
    dxi2 = J[2] * dq1 + J[3] * dq2 - js * v1 + jc * v2
    Jd = (dxi2 + kl1s2 * dq2, dxi2, kc * l1 * c2 * dq2 - dxi1, -dxi1)
    dphi = dq1 + dq2
    Jod = (-dphi * js, dphi * jc, -dphi * jc, -dphi * js)
    return (xi1, xi2), J, Jo, Jd, Jod


def _force(p1, p2, c):
    """Fictitious force F on the end effector and clearance |d| (docs/model.md §5, eq. 1).

    d is the vector from the end effector to the nearest point of the obstacle
    circle (centre o, radius rho): d = u (1 - rho/|u|) with u = o - p.
    """
    u1, u2 = c.ox - p1, c.oy - p2
    nu = np.hypot(u1, u2)
    scale = 1.0 - c.rho / nu
    d1, d2 = u1 * scale, u2 * scale
    dist = np.abs(nu - c.rho)
    if c.mode == "off":
        zero = np.zeros_like(dist)
        return zero, zero, dist
    gain = c.k * (dist - c.r) / dist            # F = k (|d| - r) d / |d|
    if c.mode == "refractory":
        gain = np.where(dist < c.r, gain, 0.0)
    return gain * d1, gain * d2, dist


def _regressor(c, s1, s2, c2, s12, dq1, dq2, qa1, qa2, qb1, qb2):
    """Distinct entries of Y(q, q', qa, qb) with Y theta = H qa + C(q,q') qb + g (docs/model.md §2).

    Y = [[a, b, s, y14, y15, a, s],
         [0, 0, s, y24, 0,   0, s]]
    """
    l1, g = c.l1, c.g
    a = qa1
    b = g * s1
    s = qa1 + qa2
    gs12 = g * s12
    y14 = l1 * (c2 * (2.0 * qa1 + qa2) - s2 * (dq2 * qb1 + (dq1 + dq2) * qb2)) + gs12
    y15 = l1 * (l1 * qa1 + b)
    y24 = l1 * (c2 * qa1 + s2 * dq1 * qb1) + gs12
    return a, b, s, y14, y15, y24


def _Y_theta(Y, th):
    """Y theta for the compact regressor of ``_regressor``."""
    a, b, s, y14, y15, y24 = Y
    s_th = s * (th[2] + th[6])
    return (a * (th[0] + th[5]) + b * th[1] + s_th + y14 * th[3] + y15 * th[4],
            s_th + y24 * th[3])


def _Y_T(Y, n1, n2):
    """Y^T n (7 entries) for the compact regressor of ``_regressor``."""
    a, b, s, y14, y15, y24 = Y
    an, sn = a * n1, s * (n1 + n2)
    return an, b * n1, sn, y14 * n1 + y24 * n2, y15 * n1, an, sn


def _dynamics(c, s1, s2, c2, s12, dq1, dq2, qb1, qb2):
    """True H(q), C(q, q') qb and g(q) (docs/model.md §2)."""
    H = (c.h11 + 2.0 * c.hk * c2, c.h12 + c.hk * c2, c.h12 + c.hk * c2, c.h22)
    h = c.hk * s2
    Cqb = (-h * (dq2 * qb1 + (dq1 + dq2) * qb2), h * dq1 * qb1)
    gs12 = c.g12 * s12
    return H, Cqb, (c.g1 * s1 + gs12, gs12)


def _closed_loop(x, t, c, out):
    """Evaluate the closed loop (docs/model.md §2-§8) on a row-major state x (19, B).

    Writes dx/dt into ``out`` (19, B) and returns the per-run outputs
    (image, image error, torque, end effector, clearance).  ``t`` is a scalar
    or an array broadcastable against the rows.
    """
    q1, q2, dq1, dq2 = x[0], x[1], x[2], x[3]
    th = x[4:11]
    z1, z2, v1, v2 = x[11], x[12], x[13], x[14]
    xo1, xo2, dxo1, dxo2 = x[15], x[16], x[17], x[18]

    kin = _kinematics(q1, q2, c.l1, c.l2)
    s1, _, s2, c2, s12, c12, p1, p2 = kin

    # §4 object path, measured through the camera, and the velocity filter (eq. 13)
    wt = c.omega * t
    # (as arrays of the state's dtype, so that a float32 state stays float32 under NEP 50)
    so1 = np.asarray(c.cx + c.rd * np.cos(wt), dtype=x.dtype)
    so2 = np.asarray(c.cy + c.rd * np.sin(wt), dtype=x.dtype)
    (xi1, xi2), J, Jo, Jd, Jod = _camera(kin, so1, so2, dq1, dq2, v1, v2, c.kc, c.l1, c.l2)
    sm1 = p1 + (c12 * xi1 - s12 * xi2) / c.kc
    sm2 = p2 + (s12 * xi1 + c12 * xi2) / c.kc
    dv1 = c.b0 * (sm1 - z1) - c.b1 * v1
    dv2 = c.b0 * (sm2 - z2) - c.b1 * v2

    # §5 fictitious force and impedance filter  M xi_o'' + B xi_o' + K xi_o = -J_o F
    F1, F2, dist = _force(p1, p2, c)
    Fi1, Fi2 = _mv(Jo, F1, F2)
    ddxo1 = -(Fi1 + c.Bb * dxo1 + c.Kk * xo1) / c.Mm
    ddxo2 = -(Fi2 + c.Bb * dxo2 + c.Kk * xo2) / c.Mm

    # §6 control law
    e1 = c.xd1 + xo1 - xi1
    e2 = c.xd2 + xo2 - xi2
    Jov1, Jov2 = _mv(Jo, v1, v2)
    Jdq1, Jdq2 = _mv(J, dq1, dq2)
    ed1 = dxo1 - Jdq1 - Jov1
    ed2 = dxo2 - Jdq2 - Jov2
    qr1, qr2 = _solve(J, dxo1 - Jov1 + c.lam * e1, dxo2 - Jov2 + c.lam * e2)
    n1, n2 = qr1 - dq1, qr2 - dq2
    Jodv1, Jodv2 = _mv(Jod, v1, v2)
    Jo_dv1, Jo_dv2 = _mv(Jo, dv1, dv2)
    Jdqr1, Jdqr2 = _mv(Jd, qr1, qr2)
    qrr1, qrr2 = _solve(J,
                        ddxo1 - Jodv1 - Jo_dv1 + c.lam * ed1 - Jdqr1,
                        ddxo2 - Jodv2 - Jo_dv2 + c.lam * ed2 - Jdqr2)
    Y = _regressor(c, s1, s2, c2, s12, dq1, dq2, qrr1, qrr2, qr1, qr2)
    Yth1, Yth2 = _Y_theta(Y, th)
    tau1 = c.K * n1 + Yth1
    tau2 = c.K * n2 + Yth2

    # §7 adaptation (sigma-modification)
    for j, ytn in enumerate(_Y_T(Y, n1, n2)):
        out[4 + j] = c.gamma * ytn - c.L * th[j]

    # §8 plant with the true parameters
    H, (Cq1, Cq2), (g1, g2) = _dynamics(c, s1, s2, c2, s12, dq1, dq2, dq1, dq2)
    ddq1, ddq2 = _solve(H, tau1 - Cq1 - g1, tau2 - Cq2 - g2)

    out[0] = dq1
    out[1] = dq2
    out[2] = ddq1
    out[3] = ddq2
    out[11] = v1
    out[12] = v2
    out[13] = dv1
    out[14] = dv2
    out[15] = dxo1
    out[16] = dxo2
    out[17] = ddxo1
    out[18] = ddxo2
    return dict(xi=(xi1, xi2), e=(e1, e2), tau=(tau1, tau2), ee=(p1, p2), clearance=dist)


def rhs(x, t, p):
    """Closed-loop vector field dx/dt (docs/model.md §8), x of shape (B, 19) -> (B, 19).

    ``t`` is a scalar (or an array of shape (B,), one time per row).
    """
    x = np.asarray(x, dtype=float)
    out = np.empty((x.shape[1], x.shape[0]))
    _closed_loop(x.T, t, _consts(p), out)
    return out.T


def outputs(x, t, p):
    """Per-run quantities at a state x (B, 19) and time t (scalar or (B,)).

    'xi' (B, 2) image of the object, 'e' (B, 2) image error xi_d + xi_o - xi,
    'tau' (B, 2) joint torques, 'ee' (B, 2) end-effector position,
    'clearance' (B,) distance |d| from the end effector to the obstacle surface.
    """
    x = np.asarray(x, dtype=float)
    scratch = np.empty((x.shape[1], x.shape[0]))
    aux = _closed_loop(x.T, t, _consts(p), scratch)
    res = {k: np.stack(v, axis=-1) for k, v in aux.items() if k != "clearance"}
    res["clearance"] = aux["clearance"]
    return res


def _rk4(x, dt, n_steps, c, record=None):
    """Classical fixed-step RK4 on a row-major state x (19, B), in place.

    t_k = k dt.  If ``record`` (n_steps + 1, 19, B) is given, every state is
    stored in it.  Stage buffers are allocated once.
    """
    k1, k2, k3, k4 = (np.empty_like(x) for _ in range(4))
    stage = np.empty_like(x)
    half, sixth = 0.5 * dt, dt / 6.0
    if record is not None:
        record[0] = x
    for i in range(n_steps):
        t = i * dt
        _closed_loop(x, t, c, k1)
        np.multiply(k1, half, out=stage)
        stage += x
        _closed_loop(stage, t + half, c, k2)
        np.multiply(k2, half, out=stage)
        stage += x
        _closed_loop(stage, t + half, c, k3)
        np.multiply(k3, dt, out=stage)
        stage += x
        _closed_loop(stage, t + dt, c, k4)
        k2 += k3
        k2 *= 2.0
        k2 += k1
        k2 += k4
        k2 *= sixth
        x += k2
        if record is not None:
            record[i + 1] = x
    return x


def simulate_rk4(p, x0, dt, n_steps, dtype=np.float64):
    """Integrate the closed loop with classical RK4 (docs/model.md §8); returns the final state (B,
    19).

    ``dtype`` is the floating type of the whole computation (float64 or float32).
    """
    x = np.array(np.asarray(x0, dtype=dtype).T, order="C")
    return _rk4(x, dt, n_steps, _consts(p)).T.copy()


def trajectory_rk4(p, x0, dt, n_steps):
    """Like ``simulate_rk4`` but returns every state, shape (n_steps + 1, B, 19)."""
    x = np.array(np.asarray(x0, dtype=float).T, order="C")
    record = np.empty((n_steps + 1,) + x.shape)
    _rk4(x, dt, n_steps, _consts(p), record)
    return record.transpose(0, 2, 1).copy()


def simulate_scipy(p, x0_single, t_end, rtol=1e-9, atol=1e-9, method="RK45"):
    """Integrate one run with ``scipy.integrate.solve_ivp``; returns the state (19,) at t_end."""
    c = _consts(p)
    out = np.empty((19, 1))

    def f(t, y):
        _closed_loop(y[:, None], t, c, out)
        return out[:, 0].copy()

    sol = solve_ivp(f, (0.0, t_end), np.asarray(x0_single, dtype=float),
                    method=method, rtol=rtol, atol=atol)
    if not sol.success:
        raise RuntimeError(sol.message)
    return sol.y[:, -1]


# ---------------------------------------------------------------------------
# self-check
# ---------------------------------------------------------------------------

def _check_closed_forms(rng, n=64, h=1e-6):
    """Finite-difference checks of J, J_o, J', J_o' and of Y theta = H qa + C qb + g."""
    c = _consts(paper_params())
    q = rng.uniform(-np.pi, np.pi, (2, n))
    dq = rng.normal(size=(2, n))
    so = rng.uniform(-1.0, 1.0, (2, n))
    v = rng.normal(size=(2, n))

    def cam(q_, so_):
        kin = _kinematics(q_[0], q_[1], c.l1, c.l2)
        return _camera(kin, so_[0], so_[1], dq[0], dq[1], v[0], v[1], c.kc, c.l1, c.l2)

    xi, J, Jo, Jd, Jod = cam(q, so)
    scale = np.max(np.abs(J))
    err = {}
    # J = d xi / d q and J_o = d xi / d s_o (central differences)
    for name, M, wrt in (("J", J, "q"), ("J_o", Jo, "s")):
        e = 0.0
        for i in range(2):
            step = np.zeros((2, 1))
            step[i] = h
            plus = cam(q + step, so)[0] if wrt == "q" else cam(q, so + step)[0]
            minus = cam(q - step, so)[0] if wrt == "q" else cam(q, so - step)[0]
            for r in range(2):
                fd = (plus[r] - minus[r]) / (2 * h)
                e = max(e, np.max(np.abs(fd - M[2 * r + i])))
        err[name] = e / scale
    # J' and J_o': d/dt along q(t) = q + t q', s_o(t) = s_o + t v
    plus, minus = cam(q + h * dq, so + h * v), cam(q - h * dq, so - h * v)
    for name, M, idx in (("J'", Jd, 1), ("J_o'", Jod, 2)):
        e = max(np.max(np.abs((plus[idx][k] - minus[idx][k]) / (2 * h) - M[k])) for k in range(4))
        err[name] = e / scale
    # Y(q, q', qa, qb) theta == H qa + C(q, q') qb + g, random physical parameters
    rp = paper_params(**{k: rng.uniform(0.1, 2.0) for k in ("m1", "m2", "lc1", "lc2", "I1", "I2")})
    cr = _consts(rp)
    qa, qb = rng.normal(size=(2, n)), rng.normal(size=(2, n))
    s1, _, s2, c2, s12, _, _, _ = _kinematics(q[0], q[1], cr.l1, cr.l2)
    Y = _regressor(cr, s1, s2, c2, s12, dq[0], dq[1], qa[0], qa[1], qb[0], qb[1])
    Yth = _Y_theta(Y, theta_true(rp))
    H, Cqb, g = _dynamics(cr, s1, s2, c2, s12, dq[0], dq[1], qb[0], qb[1])
    direct = (H[0] * qa[0] + H[1] * qa[1] + Cqb[0] + g[0],
              H[2] * qa[0] + H[3] * qa[1] + Cqb[1] + g[1])
    err["Y theta"] = max(np.max(np.abs(Yth[i] - direct[i])) for i in range(2))
    # Y^T n consistent with Y theta: n . (Y theta) == (Y^T n) . theta
    nn = rng.normal(size=(2, n))
    ytn = _Y_T(Y, nn[0], nn[1])
    th = theta_true(rp)
    err["Y^T"] = np.max(np.abs(sum(ytn[j] * th[j] for j in range(7))
                               - (nn[0] * Yth[0] + nn[1] * Yth[1])))
    return err


def main():
    """Self-check: closed forms, paper scenario, RK4 vs solve_ivp, batch timing."""
    rng = np.random.default_rng(0)
    print("(1) closed-form checks (J, J_o, J', J_o': max error / max|J| vs central"
          " differences; Y: absolute):")
    for name, e in _check_closed_forms(rng).items():
        print(f"    {name:8s} {e:.2e}")

    p = paper_params()
    dt, n = 1e-3, 20000
    x0 = initial_state(p)
    t0 = time.perf_counter()
    traj = trajectory_rk4(p, x0, dt, n)
    elapsed = time.perf_counter() - t0
    ts = dt * np.arange(n + 1)
    out = outputs(traj[:, 0, :], ts, p)
    enorm = np.linalg.norm(out["e"], axis=1)
    late = ts >= 2.0
    clear = out["clearance"]
    th_hat = traj[-1, 0, 4:11]
    print("(2) paper scenario, 20 s, dt = 1 ms, batch 1:")
    print(f"    final q               = {traj[-1, 0, :2]} rad")
    print(f"    max |e|, t in [2, 20] = {enorm[late].max():.4g} px  "
          f"(|e| at 20 s: {enorm[-1]:.4g} px)")
    print(f"    min clearance |d|     = {clear.min():.4f} m at t = {ts[clear.argmin()]:.3f} s"
          f"  (r = {p['r_act']})")
    print(f"    |d| >= r - 0.01       : {bool(clear.min() >= p['r_act'] - 0.01)}")
    print(f"    theta_hat(20)/theta   = {np.round(th_hat / theta_true(p), 3)}")
    print(f"    time                  = {elapsed:.2f} s")

    t_end = 2.0
    x_rk4 = simulate_rk4(p, x0, dt, int(round(t_end / dt)))[0]
    x_ivp = simulate_scipy(p, x0[0], t_end, rtol=1e-10, atol=1e-10)
    print("(3) RK4 (1 ms) vs solve_ivp RK45 (rtol = atol = 1e-10) at t = 2 s:")
    print(f"    max |dq|              = {np.max(np.abs(x_rk4[:2] - x_ivp[:2])):.3e} rad")
    print(f"    max |d state|         = {np.max(np.abs(x_rk4 - x_ivp)):.3e}")

    batch, steps = 4096, 200
    xb = initial_state(p, batch)
    simulate_rk4(p, xb, dt, 5)  # warm-up
    t0 = time.perf_counter()
    simulate_rk4(p, xb, dt, steps)
    elapsed = time.perf_counter() - t0
    print(f"(4) simulate_rk4, batch {batch}, {steps} steps: {elapsed:.3f} s,"
          f" {batch * steps / elapsed:.3e} run-steps/s")


if __name__ == "__main__":
    main()
