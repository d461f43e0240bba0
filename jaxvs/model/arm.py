"""The general planar n-link arm (docs/model.md §14; the paper's eq. 2–4 for any n).

Conventions of docs/model.md §1: joint ``i`` turns link ``i`` relative to link ``i - 1``,
``q1`` is measured from the downward vertical, the absolute angles are
``phi_i = q1 + ... + q_i`` and the tip (the camera, on link n, camera angle ``phi = phi_n``) is

    p(q) = sum_i l_i [sin phi_i, -cos phi_i].

Parameters ([chosen], docs/model.md §14): three per link,
``theta_i = (m_i lc_i² + I_i, m_i lc_i, m_i)``, ``3n`` entries in link order, the tip payload
folded into link n. With ``w_k = [cos phi_k, sin phi_k]`` (``dp / dphi_k = l_k w_k``), the
mass outboard of link ``a``, ``mbar_a = sum_{j>a} theta_j3``, the first moment about joint ``a``
of everything from link ``a`` outward, ``mu_a = theta_a2 + l_a mbar_a``, and
``D_a = theta_a1 + l_a² mbar_a``, the Lagrangian of docs/model.md §14 is, in the absolute
rates ``Omega = phi' = S q'`` (``S`` the lower-triangular matrix of ones),

    T = ½ Omega^T M Omega,  M_aa = D_a,  M_ab = K_ab cos(phi_a - phi_b),  K_ab = l_a mu_b (a < b)
    U = -g sum_a mu_a cos phi_a.

Its Christoffel matrix in the absolute angles is ``C_phi,kj = K_kj sin(phi_k - phi_j) Omega_j``
(zero diagonal; ``M' - 2 C_phi = -K_kj sin(phi_k - phi_j) (Omega_k + Omega_j)`` is skew), and
the linear change of coordinates ``phi = S q`` carries everything to the joints:

    H = S^T M S,  C(q, q') = S^T C_phi(Omega) S,  g = S^T (g mu_a sin phi_a)_a

(``S^T z`` is the reverse cumulative sum of ``z``). All of it is linear in ``theta`` with the
known lengths ``l`` and gravity ``g``, so the same functions evaluate the true plant (``theta``)
and the controller's model (``theta^``); ``m_1`` (``theta_13``) never enters. For n = 2 these
are docs/model.md §2's formulas exactly.

The ``*_terms`` functions work on scalar components, the form of the closed loop: a vector is a
tuple of n arrays (``q[i]`` is joint ``i + 1``), ``theta`` a tuple of 3n arrays, a matrix a
nested tuple ``A[row][col]``, ``tr`` the :class:`ArmTrig` of the absolute angles. The public
functions take arrays with trailing axes ``(..., n)`` and any leading batch axes.
"""

from __future__ import annotations
from jax import Array
from jax.typing import ArrayLike

import functools
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from . import dynamics as _dyn
from .._pytree import array_field, pytree_dataclass
from .camera import rotate, rotate_t
from ..errors import ScenarioError
from .._speed import sincos

FRICTION_SCALE = _dyn.FRICTION_SCALE  # rad/s: width of the tanh that smooths Coulomb friction

# SPEC §14 three-link preset (link 3 carries the camera); SI units.
THREE_LINK = dict(l=(0.45, 0.35, 0.20), m=(23.9, 6.0, 2.5), lc=(0.091, 0.15, 0.08),
                  I=(1.27, 0.30, 0.04))


@pytree_dataclass
class PlanarArm:
    """True physical parameters of a planar n-link arm (docs/model.md §14). SI units.

    ``l``, ``m``, ``lc``, ``I`` (n,): link lengths (m), masses (kg), distances of the centres
    of mass from the link's own joint along the link (m) and inertias about the centres of
    mass (kg m²); defaults are the three-link preset of docs/model.md §14. ``gravity`` m/s².
    ``payload`` (kg) is a point mass at the tip of link n, folded into link n by
    :func:`effective_last_link`; ``payload_step`` (kg) is added to it at ``payload_time``
    (s). Joint friction ``F_v q' + F_c tanh(q' / 0.01)`` with ``friction_viscous`` (n,)
    N m s/rad and ``friction_coulomb`` (n,) N m. Payload step and friction act on the true
    plant only (as :class:`jaxvs.Plant`'s). Leading batch axes are allowed on every field;
    :attr:`n` reads the trailing axis of ``l``. :func:`planar_arm` fills zero friction of the
    right length for another n.
    """

    l: ArrayLike = array_field(THREE_LINK["l"])
    m: ArrayLike = array_field(THREE_LINK["m"])
    lc: ArrayLike = array_field(THREE_LINK["lc"])
    I: ArrayLike = array_field(THREE_LINK["I"])  # noqa: E741
    gravity: ArrayLike = 9.81
    payload: ArrayLike = 0.0
    payload_step: ArrayLike = 0.0
    payload_time: ArrayLike = 0.0
    friction_viscous: ArrayLike = array_field((0.0, 0.0, 0.0))
    friction_coulomb: ArrayLike = array_field((0.0, 0.0, 0.0))

    @property
    def n(self) -> int:
        """Number of links, the trailing axis of ``l`` (a Python int, also under jit/vmap)."""
        return arm_n(self)


def arm_n(arm) -> int:
    """Number of links of a :class:`PlanarArm` (trailing axis of ``l``) or 2 for a
    :class:`jaxvs.Plant`."""
    if isinstance(arm, _dyn.Plant):
        return 2
    return int(np.shape(arm.l)[-1])


def planar_arm(l, m, lc, I, **fields) -> PlanarArm:  # noqa: E741
    """A :class:`PlanarArm` with the given link arrays (n,) and zero friction of length n
    unless given; other ``fields`` as :class:`PlanarArm`'s. Validated by :func:`validate_arm`."""
    shape = _shape_of(l, "l", "plant")
    n = shape[-1] if shape else 0
    fields.setdefault("friction_viscous", np.zeros(n))
    fields.setdefault("friction_coulomb", np.zeros(n))
    validate_arm(PlanarArm(l=l, m=m, lc=lc, I=I, **fields))  # names a bad field first
    f = lambda v: np.array(v, dtype=np.float64)  # noqa: E731
    return validate_arm(PlanarArm(l=f(l), m=f(m), lc=f(lc), I=f(I), **fields))


# --- validation ---------------------------------------------------------------------------------

def _shape_of(v, name, field):
    """``np.shape(v)``; a ragged sequence is a :class:`ScenarioError` naming the field."""
    try:
        return np.shape(v)
    except ValueError:
        raise ScenarioError(f"{field}.{name} must be an array of real numbers (one per link), "
                            f"got a ragged sequence {v!r:.80}") from None


def _is_traced(x) -> bool:
    return any(isinstance(v, jax.core.Tracer) for v in jax.tree_util.tree_leaves(x))


def validate_arm(arm: PlanarArm, field: str = "plant") -> PlanarArm:
    """Check an arm's fields, raising :class:`jaxvs.errors.ScenarioError` that names the
    field (``field`` prefixes the names, e.g. ``plant.lc``) and its valid range. Returns
    ``arm``. Shapes are always checked; values only when concrete (not under jit/vmap).

    ``l``, ``m``, ``lc``, ``I``, ``friction_viscous``, ``friction_coulomb``: equal trailing
    length n >= 2, finite; ``l``, ``m``, ``lc``, ``I`` > 0; friction, ``gravity``,
    ``payload``, ``payload_step``, ``payload_time`` finite and >= 0.
    """
    if not isinstance(arm, PlanarArm):
        raise ScenarioError(f"{field} must be a jaxvs.model.arm.PlanarArm, got "
                            f"{type(arm).__name__}")
    shapes = {k: _shape_of(getattr(arm, k), k, field) for k in
              ("l", "m", "lc", "I", "friction_viscous", "friction_coulomb")}
    if len(shapes["l"]) < 1 or shapes["l"][-1] < 2:
        raise ScenarioError(f"{field}.l must be an array of n >= 2 link lengths (m), "
                            f"got shape {shapes['l']}")
    n = shapes["l"][-1]
    for k, s in shapes.items():
        if len(s) < 1 or s[-1] != n:
            raise ScenarioError(f"{field}.{k} must have n = {n} entries (one per link, as "
                                f"{field}.l), got shape {s}")
    if _is_traced(arm):
        return arm
    units = {"l": "m", "m": "kg", "lc": "m", "I": "kg m²", "friction_viscous": "N m s/rad",
             "friction_coulomb": "N m", "gravity": "m/s²", "payload": "kg",
             "payload_step": "kg", "payload_time": "s"}
    for k, unit in units.items():
        raw = getattr(arm, k)
        try:
            kind = np.asarray(raw).dtype.kind
            v = np.asarray(raw, dtype=np.float64)
        except (TypeError, ValueError):
            kind = "O"
        if kind not in "biuf":
            raise ScenarioError(f"{field}.{k} must be real numbers ({unit}), got "
                                f"{type(raw).__name__} {raw!r:.80}")
        positive = k in ("l", "m", "lc", "I")
        bad = ~np.isfinite(v) | ((v <= 0) if positive else (v < 0))
        if np.any(bad):
            rng = "> 0" if positive else ">= 0"
            raise ScenarioError(f"{field}.{k} must be finite and {rng} ({unit}), got "
                                f"{np.asarray(getattr(arm, k)).tolist()}")
    return arm


# --- parameters ---------------------------------------------------------------------------------

def _parts(a):
    """Components of the trailing axis of ``a`` as a tuple (``a[..., i]``)."""
    if not hasattr(a, "shape"):
        a = np.asarray(a, dtype=np.float64)
    return tuple(a[..., i] for i in range(a.shape[-1]))


def _stack(parts):
    if any(isinstance(p, jax.Array) for p in parts):
        return jnp.stack(jnp.broadcast_arrays(*parts), -1)
    return np.stack(np.broadcast_arrays(*(np.asarray(p, dtype=np.float64) for p in parts)), -1)


def effective_last_link(arm: PlanarArm):
    """Link n with the tip payload folded in, ``(m_n', lc_n', I_n')`` (kg, m, kg m²): mass
    ``m_n + m_p``, centre of mass ``(m_n lc_n + m_p l_n) / m_n'`` and inertia about joint n
    conserved, ``m_n lc_n² + I_n + m_p l_n² = m_n' lc_n'² + I_n'`` (as
    :func:`jaxvs.model.dynamics.effective_link2`)."""
    l, m, lc, I = (_parts(getattr(arm, k))[-1] for k in ("l", "m", "lc", "I"))  # noqa: E741
    mp = arm.payload
    mn = m + mp
    lcn = (m * lc + mp * l) / mn
    In = I + m * lc**2 + mp * l**2 - mn * lcn**2
    return mn, lcn, In


def theta_components(arm: PlanarArm):
    """The 3n components of ``theta`` (docs/model.md §14), ``(m_i lc_i² + I_i, m_i lc_i, m_i)``
    per link in link order, payload folded into link n; a tuple in the arm's array type."""
    m, lc, I = (list(_parts(getattr(arm, k))) for k in ("m", "lc", "I"))  # noqa: E741
    m[-1], lc[-1], I[-1] = effective_last_link(arm)
    out = []
    for mi, ci, Ii in zip(m, lc, I):
        out += [mi * ci**2 + Ii, mi * ci, mi]
    return tuple(out)


def theta_from_arm(arm: PlanarArm):
    """``theta`` (docs/model.md §14), shape ``(..., 3n)``."""
    return _stack(theta_components(arm))


def theta_after_step(arm: PlanarArm):
    """The 3n components of ``theta`` once ``payload_step`` has been added
    (``t >= payload_time``)."""
    return theta_components(arm.replace(payload=arm.payload + arm.payload_step))


def arm_from_plant(plant) -> PlanarArm:
    """The paper's 2-link :class:`jaxvs.Plant` as a 2-link :class:`PlanarArm`: ``l = (l1,
    l2)``, ``m = (m1, m2)``, ``lc``, ``I`` likewise, same gravity, payload and friction."""
    f = lambda a, b: _stack((a, b))  # noqa: E731
    return PlanarArm(l=f(plant.l1, plant.l2), m=f(plant.m1, plant.m2),
                     lc=f(plant.lc1, plant.lc2), I=f(plant.I1, plant.I2),
                     gravity=plant.gravity, payload=plant.payload,
                     payload_step=plant.payload_step, payload_time=plant.payload_time,
                     friction_viscous=plant.friction_viscous,
                     friction_coulomb=plant.friction_coulomb)


def theta_to_paper(theta):
    """The general 2-link ``theta`` (..., 6) ``[m1 lc1² + I1, m1 lc1, m1, m2 lc2² + I2,
    m2 lc2, m2]`` as the paper's (..., 7) ``[m1 lc1², m1 lc1, m2 lc2², m2 lc2, m2, I1, I2]``
    (docs/model.md §2).

    The dynamics see ``m_i lc_i²`` and ``I_i`` only as their sum; the split uses the physical
    relation ``m lc² = (m lc)² / m`` (zero where ``m = 0``), so that the map inverts
    :func:`theta_from_paper` for physical parameters and ``Y7 theta7 = Y6 theta6`` for any
    ``theta6``. Homogeneous of degree 1 (``0.6 theta`` maps to ``0.6 theta``)."""
    t = _parts(theta)
    if len(t) != 6:
        raise ScenarioError(f"theta must have 6 entries (a 2-link arm), got {len(t)}")
    xp = jnp if any(isinstance(v, jax.Array) for v in t) else np

    def split(a, b, m):
        safe = xp.where(m != 0, m, 1.0)
        mlc2 = xp.where(m != 0, b * b / safe, 0.0)
        return mlc2, a - mlc2

    a1, i1 = split(t[0], t[1], t[2])
    a2, i2 = split(t[3], t[4], t[5])
    return _stack((a1, t[1], a2, t[4], t[5], i1, i2))


def theta_from_paper(theta7, m1=None):
    """The paper's ``theta`` (..., 7) as the general 2-link ``theta`` (..., 6):
    ``[t0 + t5, t1, m1, t2 + t6, t3, t4]``. ``m1`` does not enter the dynamics and is not in
    the paper's vector; by default it is ``t1² / t0`` (``(m1 lc1)² / (m1 lc1²)``, exact for
    physical parameters, degree 1)."""
    t = _parts(theta7)
    if len(t) != 7:
        raise ScenarioError(f"theta7 must have 7 entries (the paper's vector), got {len(t)}")
    if m1 is None:
        m1 = t[1] * t[1] / t[0]
    return _stack((t[0] + t[5], t[1], m1, t[2] + t[6], t[3], t[4]))


# --- kinematics (component form) ----------------------------------------------------------------

class ArmTrig(NamedTuple):
    """Sines ``s`` and cosines ``c`` of the absolute angles ``phi_i = q1 + ... + q_i``
    (n-tuples); the camera angle is ``phi_n``: ``(c[-1], s[-1])``."""

    s: tuple
    c: tuple


def cumulative(x):
    """``S x``: running sums ``(x1, x1 + x2, ...)`` (joint to absolute angles or rates)."""
    out, acc = [], None
    for v in x:
        acc = v if acc is None else acc + v
        out.append(acc)
    return tuple(out)


def reverse_cumulative(z):
    """``S^T z``: ``(z1 + ... + zn, ..., zn)`` (absolute-angle torques to joint torques)."""
    out, acc = [], None
    for v in reversed(z):
        acc = v if acc is None else acc + v
        out.append(acc)
    return tuple(reversed(out))


def differences(x):
    """``S^-1 x``: ``(x1, x2 - x1, ...)`` (absolute to joint rates or accelerations)."""
    return (x[0],) + tuple(x[i] - x[i - 1] for i in range(1, len(x)))


def arm_trig(q) -> ArmTrig:
    """:class:`ArmTrig` of the joint angles ``q`` (n-tuple, rad), with
    :func:`jaxvs._speed.fastmath.sincos` (``jnp.sin``/``cos`` in float64)."""
    sc = [sincos(phi) for phi in cumulative(q)]
    return ArmTrig(tuple(a for a, _ in sc), tuple(b for _, b in sc))


def relative(tr: ArmTrig, a: int, b: int):
    """``(cos(phi_a - phi_b), sin(phi_a - phi_b))`` (0-based link indices)."""
    return (tr.c[a] * tr.c[b] + tr.s[a] * tr.s[b], tr.s[a] * tr.c[b] - tr.c[a] * tr.s[b])


def end_effector_terms(l, tr: ArmTrig):
    """Tip ``p(q) = sum_i l_i [sin phi_i, -cos phi_i]`` as a pair (m)."""
    px = sum(l[i] * tr.s[i] for i in range(len(l)))
    py = -sum(l[i] * tr.c[i] for i in range(len(l)))
    return px, py


def camera_angle_terms(tr: ArmTrig):
    """``(cos phi, sin phi)`` of the camera angle ``phi = phi_n``."""
    return tr.c[-1], tr.s[-1]


def tip_jacobian_terms(l, tr: ArmTrig):
    """Columns of ``dp/dq`` (m/rad): an n-tuple of pairs, column ``i`` =
    ``sum_{k>=i} l_k [cos phi_k, sin phi_k]``."""
    x = reverse_cumulative([l[k] * tr.c[k] for k in range(len(l))])
    y = reverse_cumulative([l[k] * tr.s[k] for k in range(len(l))])
    return tuple(zip(x, y))


# --- dynamics (component form) ------------------------------------------------------------------

class Moments(NamedTuple):
    """Link sums of ``theta`` (module docstring): ``diag[a] = D_a = theta_a1 + l_a² mbar_a``
    (kg m²), ``mu[a] = theta_a2 + l_a mbar_a`` (kg m), n-tuples."""

    diag: tuple
    mu: tuple


def moments(th, l) -> Moments:
    """:class:`Moments` of ``theta`` components ``th`` (3n) and lengths ``l`` (n)."""
    n = len(l)
    diag, mu = [None] * n, [None] * n
    diag[n - 1], mu[n - 1] = th[3 * n - 3], th[3 * n - 2]
    mbar = th[3 * n - 1]
    for k in range(n - 2, -1, -1):
        diag[k] = th[3 * k] + l[k] * l[k] * mbar
        mu[k] = th[3 * k + 1] + l[k] * mbar
        mbar = mbar + th[3 * k + 2]
    return Moments(tuple(diag), tuple(mu))


def _coupling(mo: Moments, l, a, b):
    """``K_ab = l_min(a,b) mu_max(a,b)`` (a != b)."""
    return l[a] * mo.mu[b] if a < b else l[b] * mo.mu[a]


def _congruence(A):
    """``S^T A S`` of a nested n×n tuple (double reverse cumulative sum)."""
    n = len(A)
    rows = [reverse_cumulative(A[a]) for a in range(n)]                 # (A S)[a][j]
    cols = [reverse_cumulative([rows[a][j] for a in range(n)]) for j in range(n)]
    return tuple(tuple(cols[j][i] for j in range(n)) for i in range(n))


def absolute_inertia_terms(th, l, tr: ArmTrig, mo: Moments | None = None):
    """``M`` (nested n×n tuple, kg m²): kinetic energy ``½ Omega^T M Omega`` in the absolute
    rates; symmetric (the same array at ``[a][b]`` and ``[b][a]``)."""
    mo = moments(th, l) if mo is None else mo
    n = len(l)
    M = [[None] * n for _ in range(n)]
    for a in range(n):
        M[a][a] = mo.diag[a]
        for b in range(a + 1, n):
            M[a][b] = M[b][a] = _coupling(mo, l, a, b) * relative(tr, a, b)[0]
    return tuple(tuple(r) for r in M)


def inertia_terms(th, l, tr: ArmTrig, mo: Moments | None = None):
    """``H(q) = S^T M S`` (nested n×n tuple, kg m²; symmetric: entries ``[i][j]`` for
    ``i > j`` are those of ``[j][i]``)."""
    H = _congruence(absolute_inertia_terms(th, l, tr, mo))
    n = len(l)
    return tuple(tuple(H[min(i, j)][max(i, j)] for j in range(n)) for i in range(n))


def _abs_apply(th, l, tr, mo, y):
    """``M y`` for an n-tuple ``y`` of absolute-angle quantities."""
    n = len(l)
    out = []
    for a in range(n):
        acc = mo.diag[a] * y[a]
        for b in range(n):
            if b != a:
                acc = acc + _coupling(mo, l, a, b) * relative(tr, a, b)[0] * y[b]
        out.append(acc)
    return out


def inertia_apply_terms(th, l, tr: ArmTrig, x, mo: Moments | None = None):
    """``H(q) x`` (n-tuple) for an n-tuple ``x`` of joint quantities (e.g. ``q_a``)."""
    mo = moments(th, l) if mo is None else mo
    return reverse_cumulative(_abs_apply(th, l, tr, mo, cumulative(x)))


def _abs_coriolis(th, l, tr, mo, Om, u):
    """``C_phi(Omega) u``: ``sum_{j != k} K_kj sin(phi_k - phi_j) Omega_j u_j``."""
    n = len(l)
    out = []
    for k in range(n):
        acc = None
        for j in range(n):
            if j != k:
                t = _coupling(mo, l, k, j) * relative(tr, k, j)[1] * (Om[j] * u[j])
                acc = t if acc is None else acc + t
        out.append(acc)
    return out


def coriolis_terms(th, l, tr: ArmTrig, dq, mo: Moments | None = None):
    """``C(q, q')`` in Christoffel form (nested n×n tuple, kg m²/s); ``dq`` n-tuple (rad/s)."""
    mo = moments(th, l) if mo is None else mo
    n = len(l)
    Om = cumulative(dq)
    zero = 0.0 * Om[0]
    Cp = [[zero if j == k else _coupling(mo, l, k, j) * relative(tr, k, j)[1] * Om[j]
           for j in range(n)] for k in range(n)]
    return _congruence(Cp)


def coriolis_apply_terms(th, l, tr: ArmTrig, dq, v, mo: Moments | None = None):
    """``C(q, q') v`` (n-tuple, N m) for n-tuples ``dq`` (measured rates, rad/s) and ``v``
    (e.g. ``q_r'``)."""
    mo = moments(th, l) if mo is None else mo
    return reverse_cumulative(_abs_coriolis(th, l, tr, mo, cumulative(dq), cumulative(v)))


def gravity_terms(th, l, g, tr: ArmTrig, mo: Moments | None = None):
    """``g(q) = dU/dq`` (n-tuple, N m): ``g_i = g sum_{k>=i} mu_k sin phi_k``."""
    mo = moments(th, l) if mo is None else mo
    return reverse_cumulative([g * mo.mu[k] * tr.s[k] for k in range(len(l))])


def potential_energy_terms(th, l, g, tr: ArmTrig, mo: Moments | None = None):
    """``U = sum_i m_i g y_ci = -g sum_a mu_a cos phi_a`` (J; zero at the height of joint 1)."""
    mo = moments(th, l) if mo is None else mo
    return -g * sum(mo.mu[a] * tr.c[a] for a in range(len(l)))


def kinetic_energy_terms(th, l, tr: ArmTrig, dq, mo: Moments | None = None):
    """``T = ½ q'^T H q' = ½ Omega^T M Omega`` (J)."""
    mo = moments(th, l) if mo is None else mo
    Om = cumulative(dq)
    MOm = _abs_apply(th, l, tr, mo, Om)
    return 0.5 * sum(Om[a] * MOm[a] for a in range(len(l)))


def dynamics_terms(th, l, g, tr: ArmTrig, dq, qa, qb, mo: Moments | None = None):
    """``H(q) q_a + C(q, q') q_b + g(q)`` (n-tuple, N m) without forming a matrix: equals
    ``Y(q, q', q_a, q_b) theta`` (Property 3.2); with ``q_a = q_r''``, ``q_b = q_r'`` it is
    the feed-forward of eq. (15)."""
    mo = moments(th, l) if mo is None else mo
    A, B, Om = cumulative(qa), cumulative(qb), cumulative(dq)
    MA = _abs_apply(th, l, tr, mo, A)
    CB = _abs_coriolis(th, l, tr, mo, Om, B)
    return reverse_cumulative([MA[k] + CB[k] + g * mo.mu[k] * tr.s[k] for k in range(len(l))])


def solve_spd_terms(A, b):
    """``A^-1 b`` for a symmetric positive definite nested n×n tuple ``A`` (only ``A[i][j]``
    with ``i >= j`` is read) and an n-tuple ``b``: unrolled ``L D L^T`` (no square roots)."""
    n = len(b)
    L = [[None] * n for _ in range(n)]
    dinv = [None] * n
    d = [None] * n
    for j in range(n):
        dj = A[j][j]
        for k in range(j):
            dj = dj - L[j][k] * L[j][k] * d[k]
        d[j], dinv[j] = dj, 1.0 / dj
        for i in range(j + 1, n):
            a = A[i][j]
            for k in range(j):
                a = a - L[i][k] * L[j][k] * d[k]
            L[i][j] = a * dinv[j]
    y = [None] * n
    for i in range(n):
        y[i] = b[i]
        for k in range(i):
            y[i] = y[i] - L[i][k] * y[k]
    x = [None] * n
    for i in range(n - 1, -1, -1):
        x[i] = y[i] * dinv[i]
        for k in range(i + 1, n):
            x[i] = x[i] - L[k][i] * x[k]
    return tuple(x)


def forward_dynamics_terms(th, l, g, tr: ArmTrig, dq, tau, mo: Moments | None = None):
    """``q'' = H^-1 (tau - C q' - g)`` (eq. 2; n-tuple, rad/s²) from n-tuples ``dq`` (rad/s)
    and ``tau`` (N m). Solved in the absolute angles: ``M phi'' = S^-T tau - C_phi Omega -
    g_phi`` (``(S^-T tau)_k = tau_k - tau_{k+1}``), then ``q'' = S^-1 phi''``."""
    mo = moments(th, l) if mo is None else mo
    n = len(l)
    Om = cumulative(dq)
    cor = _abs_coriolis(th, l, tr, mo, Om, Om)
    rhs = []
    for k in range(n):
        t = tau[k] - tau[k + 1] if k + 1 < n else tau[k]
        t = t - g * mo.mu[k] * tr.s[k]
        rhs.append(t - cor[k] if cor[k] is not None else t)
    ddphi = solve_spd_terms(absolute_inertia_terms(th, l, tr, mo), rhs)
    return differences(ddphi)


def regressor_terms(l, g, tr: ArmTrig, dq, qa, qb):
    """Rows of ``Y(q, q', q_a, q_b)`` with ``Y theta = H q_a + C(q, q') q_b + g`` (Property
    3.2, eq. 4; docs/model.md §14): an n-tuple of rows, each a 3n-tuple whose structural
    zeros are ``None`` (row ``i`` only has the columns of links ``j >= i``; column
    ``theta_13 = m_1`` is ``None`` in every row). Only the known ``l`` and ``g`` are used.

    In the absolute angles (``A = S q_a``, ``B = S q_b``, ``Omega = S q'``,
    ``E_kj = cos(phi_k - phi_j) A_j + sin(phi_k - phi_j) Omega_j B_j``,
    ``G_k = g sin phi_k + sum_{j<k} l_j E_kj``) row k has ``A_k`` at ``theta_k1``, ``G_k`` at
    ``theta_k2`` and, for links ``i > k``, ``l_k E_ki`` at ``theta_i2`` and
    ``l_k (l_k A_k + G_k + sum_{k<j<i} l_j E_kj)`` at ``theta_i3``; ``Y = S^T Y_phi``."""
    n = len(l)
    A, B, Om = cumulative(qa), cumulative(qb), cumulative(dq)

    def E(k, j):
        c, s = relative(tr, k, j)
        return c * A[j] + s * (Om[j] * B[j])

    rows = []
    for k in range(n):
        row = [None] * (3 * n)
        G = g * tr.s[k]
        for j in range(k):
            G = G + l[j] * E(k, j)
        row[3 * k], row[3 * k + 1] = A[k], G
        base = l[k] * A[k] + G
        for i in range(k + 1, n):
            e = l[k] * E(k, i)
            row[3 * i + 1] = e
            row[3 * i + 2] = l[k] * base
            base = base + l[i] * E(k, i)
        rows.append(row)
    out = [None] * n                                                   # Y = S^T Y_phi
    acc = [None] * (3 * n)
    for k in range(n - 1, -1, -1):
        acc = [a if b is None else (b if a is None else a + b) for a, b in zip(acc, rows[k])]
        out[k] = tuple(acc)
    return tuple(out)


def regressor_apply(rows, th):
    """``Y theta`` (n-tuple) for the rows of :func:`regressor_terms` and 3n components."""
    out = []
    for row in rows:
        acc = None
        for y, t in zip(row, th):
            if y is not None:
                acc = y * t if acc is None else acc + y * t
        out.append(acc)
    return tuple(out)


def regressor_transpose_apply(rows, v):
    """``Y^T v`` (3n-tuple) for the rows of :func:`regressor_terms` and an n-tuple ``v``
    (the adaptation law's ``Y^T nu'``); structural-zero columns give zeros."""
    out = [None] * len(rows[0])
    for row, vi in zip(rows, v):
        for c, y in enumerate(row):
            if y is not None:
                out[c] = y * vi if out[c] is None else out[c] + y * vi
    zero = jnp.zeros_like(v[0])
    return tuple(zero if o is None else o for o in out)


def friction_terms(Fv, Fc, dq):
    """Joint friction torques ``F_v q' + F_c tanh(q' / 0.01)`` (n-tuple, N m)."""
    return tuple(Fv[i] * dq[i] + Fc[i] * jnp.tanh(dq[i] / FRICTION_SCALE)
                 for i in range(len(dq)))


# --- camera (component form; docs/model.md §3 with this p and phi) ------------------------------

def project_terms(kc, tr: ArmTrig, p, s_o):
    """Image ``xi = k_c R(phi)^T (s_o - p)`` (eq. 5, pair, px) of the object at ``s_o``
    seen from the tip ``p`` (pairs, m), camera angle ``phi = phi_n``."""
    c, s = camera_angle_terms(tr)
    return rotate_t(c, s, kc * (s_o[0] - p[0]), kc * (s_o[1] - p[1]))


def reconstruct_terms(kc, tr: ArmTrig, p, xi):
    """Object position ``p + R(phi) xi / k_c`` (pair, m) from an image point."""
    c, s = camera_angle_terms(tr)
    rx, ry = rotate(c, s, xi[0] / kc, xi[1] / kc)
    return p[0] + rx, p[1] + ry


def _camera_frame(l, tr):
    """``(cos, sin)(phi_k - phi_n)`` for k < n (the camera-frame direction of ``w_k``)."""
    n = len(l)
    return [relative(tr, k, n - 1) for k in range(n - 1)]


def image_jacobian_terms(kc, l, tr: ArmTrig, xi):
    """``J = d xi / d q`` (px/rad) at image point ``xi`` (pair, px): nested ``J[row][col]``,
    2 rows of n. Column ``i`` is ``(xi2, -xi1) - k_c R(phi)^T dp/dq_i``, with
    ``R(phi)^T dp/dq_i = sum_{k>=i} l_k [cos(phi_k - phi_n), sin(phi_k - phi_n)]`` (the first
    term is the camera's rotation, ``d phi / d q_i = 1``)."""
    n = len(l)
    rel = _camera_frame(l, tr)
    rx = [l[n - 1]]
    ry = [None]
    for k in range(n - 2, -1, -1):
        rx.append(rx[-1] + l[k] * rel[k][0])
        t = l[k] * rel[k][1]
        ry.append(t if ry[-1] is None else ry[-1] + t)
    rx, ry = rx[::-1], ry[::-1]
    row1 = tuple(xi[1] - kc * rx[i] for i in range(n))
    row2 = tuple(-xi[0] if ry[i] is None else -xi[0] - kc * ry[i] for i in range(n))
    return row1, row2


def image_jacobian_rate_terms(kc, l, tr: ArmTrig, dq, dxi):
    """``J'``, the total time derivative of :func:`image_jacobian_terms` along ``q'``
    (n-tuple, rad/s) and the image velocity ``xi'`` (pair, px/s; eq. 7: ``J q' + J_o v_o``):
    column ``i`` is ``(xi2', -xi1') - k_c sum_{k>=i} l_k (Omega_k - Omega_n)
    [-sin(phi_k - phi_n), cos(phi_k - phi_n)]``. Nested ``J'[row][col]`` (px/s/rad)."""
    n = len(l)
    rel = _camera_frame(l, tr)
    Om = cumulative(dq)
    ax, ay = [None], [None]
    for k in range(n - 2, -1, -1):
        w = l[k] * (Om[k] - Om[n - 1])
        tx, ty = -w * rel[k][1], w * rel[k][0]
        ax.append(tx if ax[-1] is None else ax[-1] + tx)
        ay.append(ty if ay[-1] is None else ay[-1] + ty)
    ax, ay = ax[::-1], ay[::-1]
    row1 = tuple(dxi[1] if ax[i] is None else dxi[1] - kc * ax[i] for i in range(n))
    row2 = tuple(-dxi[0] if ay[i] is None else -dxi[0] - kc * ay[i] for i in range(n))
    return row1, row2


# --- public vector functions (trailing axes (..., n), any leading batch axes) -------------------

def _setup(arm, q):
    th = theta_components(arm)
    l = _parts(arm.l)
    return th, l, arm_trig(_parts(q))


def _vec(parts):
    return jnp.stack(jnp.broadcast_arrays(*parts), -1)


def _mat(rows):
    return jnp.stack([_vec(r) for r in rows], -2)


def inertia(arm: PlanarArm, q):
    """Inertia matrix ``H(q)`` (eq. 2), shape ``(..., n, n)`` (kg m²)."""
    th, l, tr = _setup(arm, q)
    return _mat(inertia_terms(th, l, tr))


def coriolis(arm: PlanarArm, q, dq):
    """Coriolis/centripetal matrix ``C(q, q')`` in Christoffel form (``H' - 2C`` skew:
    Property 3.1, eq. 3), ``(..., n, n)`` (kg m²/s)."""
    th, l, tr = _setup(arm, q)
    return _mat(coriolis_terms(th, l, tr, _parts(dq)))


def gravity(arm: PlanarArm, q):
    """Gravity torques ``g(q)``, shape ``(..., n)`` (N m)."""
    th, l, tr = _setup(arm, q)
    return _vec(gravity_terms(th, l, arm.gravity, tr))


def inverse_dynamics(arm: PlanarArm, q, dq, ddq):
    """``H(q) q'' + C(q, q') q' + g(q)`` (eq. 2), shape ``(..., n)`` (N m)."""
    th, l, tr = _setup(arm, q)
    dq = _parts(dq)
    return _vec(dynamics_terms(th, l, arm.gravity, tr, dq, _parts(ddq), dq))


def regressor(arm: PlanarArm, q, dq, qa, qb):
    """Regressor ``Y(q, q', q_a, q_b)``, shape ``(..., n, 3n)``, ``Y theta = H q_a +
    C(q, q') q_b + g`` (Property 3.2, eq. 4); only the known ``l`` and gravity are used."""
    _, l, tr = _setup(arm, q)
    rows = regressor_terms(l, arm.gravity, tr, _parts(dq), _parts(qa), _parts(qb))
    ref = jnp.zeros(jnp.broadcast_shapes(*(jnp.shape(y) for r in rows for y in r
                                           if y is not None)))
    ref = ref.astype(jnp.result_type(*(y for r in rows for y in r if y is not None)))
    return _mat([[ref if y is None else y for y in r] for r in rows])


def forward_dynamics(arm: PlanarArm, q, dq, tau):
    """Joint accelerations ``q'' = H^-1 (tau - C q' - g)``, shape ``(..., n)`` (rad/s²)."""
    th, l, tr = _setup(arm, q)
    return _vec(forward_dynamics_terms(th, l, arm.gravity, tr, _parts(dq), _parts(tau)))


def friction(arm: PlanarArm, dq):
    """Joint friction torques of the true plant, ``(..., n)`` N m."""
    f = friction_terms(_parts(jnp.asarray(arm.friction_viscous)),
                       _parts(jnp.asarray(arm.friction_coulomb)), _parts(dq))
    return _vec(f)


def kinetic_energy(arm: PlanarArm, q, dq):
    """Kinetic energy ``½ q'^T H q'``, shape ``(...)`` (J)."""
    th, l, tr = _setup(arm, q)
    return kinetic_energy_terms(th, l, tr, _parts(dq))


def potential_energy(arm: PlanarArm, q):
    """Potential energy ``sum_i m_i g y_ci``, shape ``(...)`` (J; zero at joint 1's height)."""
    th, l, tr = _setup(arm, q)
    return potential_energy_terms(th, l, arm.gravity, tr)


def end_effector(arm: PlanarArm, q):
    """Tip (= camera) position ``p(q)``, shape ``(..., 2)`` (m)."""
    return _vec(end_effector_terms(_parts(arm.l), arm_trig(_parts(q))))


def tip_jacobian(arm: PlanarArm, q):
    """``dp/dq``, shape ``(..., 2, n)`` (m/rad)."""
    cols = tip_jacobian_terms(_parts(arm.l), arm_trig(_parts(q)))
    return _mat([[c[0] for c in cols], [c[1] for c in cols]])


def project(arm: PlanarArm, camera, q, s_o):
    """Image ``xi`` (px, ``(..., 2)``) of the object at ``s_o`` (m) seen from joints ``q``
    (eq. 5 with the camera on link n)."""
    tr = arm_trig(_parts(q))
    p = end_effector_terms(_parts(arm.l), tr)
    return _vec(project_terms(camera.kc, tr, p, _parts(s_o)))


def image_jacobian(arm: PlanarArm, camera, q, s_o):
    """``J = d xi / d q`` (px/rad), shape ``(..., 2, n)``."""
    tr = arm_trig(_parts(q))
    l = _parts(arm.l)
    xi = project_terms(camera.kc, tr, end_effector_terms(l, tr), _parts(s_o))
    return _mat(image_jacobian_terms(camera.kc, l, tr, xi))


def object_jacobian(camera, q):
    """``J_o = d xi / d s_o = k_c R(phi)^T`` (px/m), ``(..., 2, 2)``, ``phi = q1 + ... +
    qn``."""
    s, c = sincos(jnp.sum(jnp.asarray(q), -1))
    kc = camera.kc
    return _mat([[kc * c, kc * s], [-kc * s, kc * c]])


def object_jacobian_rate(camera, q, dq):
    """``J_o'`` along ``q'`` (px/m/s), ``(..., 2, 2)``: ``k_c phi' dR(phi)^T/dphi`` with
    ``phi' = q1' + ... + qn'``; ``J_o' v = phi' (J_o v)_perp``, ``(a, b)_perp = (b, -a)``."""
    s, c = sincos(jnp.sum(jnp.asarray(q), -1))
    w = camera.kc * jnp.sum(jnp.asarray(dq), -1)
    return _mat([[-w * s, w * c], [-w * c, -w * s]])


def image_jacobian_rate(arm: PlanarArm, camera, q, dq, s_o, v_o):
    """``J'``: total time derivative of ``J`` along ``(q', v_o)`` (px/s/rad), shape
    ``(..., 2, n)``."""
    tr = arm_trig(_parts(q))
    l = _parts(arm.l)
    kc = camera.kc
    xi = project_terms(kc, tr, end_effector_terms(l, tr), _parts(s_o))
    J = image_jacobian_terms(kc, l, tr, xi)
    dqp, v = _parts(dq), _parts(v_o)
    c, s = camera_angle_terms(tr)
    jov = rotate_t(c, s, kc * v[0], kc * v[1])
    dxi = tuple(sum(J[r][i] * dqp[i] for i in range(len(l))) + jov[r] for r in range(2))
    return _mat(image_jacobian_rate_terms(kc, l, tr, dqp, dxi))


def hcg(plant, q, dq):
    """``(H, C, g)`` of either plant kind at ``(q, q')``: ``(..., n, n)``, ``(..., n, n)``,
    ``(..., n)``. A :class:`jaxvs.Plant` uses :mod:`jaxvs.model.dynamics`' closed forms (n = 2),
    a :class:`PlanarArm` this module's."""
    if isinstance(plant, _dyn.Plant):
        return (_dyn.inertia(plant, q), _dyn.coriolis(plant, q, dq), _dyn.gravity(plant, q))
    th, l, tr = _setup(plant, q)
    dq = _parts(dq)
    mo = moments(th, l)
    return (_mat(inertia_terms(th, l, tr, mo)), _mat(coriolis_terms(th, l, tr, dq, mo)),
            _vec(gravity_terms(th, l, plant.gravity, tr, mo)))


# --- constants for the Section 5 checks ---------------------------------------------------------

class InertiaExtremes(NamedTuple):
    """``lam_max = max_q lambda_max(H(q))`` (= ``sup_q sigma_max(H)``, H being symmetric
    positive definite) and ``lam_min = min_q lambda_min(H(q))`` (kg m²), with joint vectors
    ``q_max``, ``q_min`` (n,) where they are attained (``q1 = 0``: H does not depend on it)."""

    lam_max: Array
    lam_min: Array
    q_max: Array
    q_min: Array


def default_grid_points(n: int) -> int:
    """Points per relative angle of the coarse grid: about 4096 grid points in all, at least
    8 per angle, even (so that 0 and pi are grid points)."""
    k = max(8, int(np.floor(4096.0 ** (1.0 / max(n - 1, 1)) + 1e-9)))
    return k - (k % 2)


@functools.partial(jax.jit, static_argnums=(2, 3, 4))
def _extremes_one(th, l, points, rounds, starts):
    n = l.shape[-1]
    d = n - 1
    thc, lc = _parts(th), _parts(l)
    dtype = jnp.result_type(th, l)

    def eig(r):                                            # r: (..., d) relative angles
        q = (jnp.zeros(r.shape[:-1], dtype),) + tuple(r[..., i] for i in range(d))
        ev = jnp.linalg.eigvalsh(_mat(inertia_terms(thc, lc, arm_trig(q))))
        return ev[..., -1], ev[..., 0]

    h0 = 2.0 * np.pi / points
    axis = -np.pi + h0 * np.arange(points)
    grid = jnp.asarray(np.stack(np.meshgrid(*([axis] * d), indexing="ij"), -1).reshape(-1, d),
                       dtype)
    lmax, lmin = eig(grid)
    offs = jnp.asarray(np.stack(np.meshgrid(*([np.arange(-2, 3)] * d), indexing="ij"),
                                -1).reshape(-1, d), dtype)

    mid = (offs.shape[0] - 1) // 2                          # the zero offset (the centre)

    def refine(centre, sign):
        def body(i, carry):
            c, h = carry
            cand = c + h * offs
            val = sign * eig(cand)[0 if sign > 0 else 1]
            best = jnp.argmax(val)
            moved = val[best] > val[mid]
            return cand[best], jnp.where(moved, h, 0.5 * h)
        c, _ = jax.lax.fori_loop(0, rounds, body, (centre, jnp.asarray(0.5 * h0, dtype)))
        return c, eig(c)[0 if sign > 0 else 1]

    k = min(starts, grid.shape[0])
    out = []
    for sign, vals in ((1.0, lmax), (-1.0, lmin)):
        _, idx = jax.lax.top_k(sign * vals, k)
        cs, vs = jax.vmap(lambda c: refine(c, sign))(grid[idx])
        best = jnp.argmax(sign * vs)
        out.append((vs[best], jnp.concatenate([jnp.zeros((1,), dtype), cs[best]])))
    (vmax, qmax), (vmin, qmin) = out
    return vmax, vmin, qmax, qmin


def inertia_extremes(theta, l, points: int | None = None, rounds: int = 64,
                     starts: int = 4) -> InertiaExtremes:
    """Extremes of the eigenvalues of ``H(q)`` over all ``q`` (for ``beta_1 = ½ sup
    sigma_max(H)`` and ``lam_H`` of the Section 5 checks, docs/model.md §13–§14) for
    ``theta`` (..., 3n) and lengths ``l`` (..., n); jit/vmap-able.

    Method: ``H`` depends on ``q2 ... qn`` only (2 pi periodic). (1) A coarse grid of
    ``points`` values per relative angle on ``[-pi, pi)`` (default
    :func:`default_grid_points`: about 4096 points in all; even, so that 0 and pi are on it),
    ``eigvalsh`` at each point. (2) From each of the ``starts`` best grid points, ``rounds``
    rounds of a pattern search: a local grid of 5 points per angle, spacing ``h`` (first
    ``h0 / 2``, ``h0 = 2 pi / points``: it spans ``±h0``), around the current point; move to
    its best point if that improves on the current one, otherwise halve ``h``. The value
    improves monotonically and the point converges to a local extreme (``h`` ends below
    ``h0 / 2^k`` after k halvings; the default 64 rounds leave ``h`` at rounding level, or the
    search still walking along a flat valley). It finds the global extreme when one of the
    best coarse points lies in its basin (extremes narrower than the grid spacing could be
    missed). For n = 2 the extremes are at ``q2 = 0, pi``
    (:func:`jaxvs.analysis.theory.inertia_extremes`),
    both grid points. ``eigvalsh`` of H also gives ``sigma_max``: H is symmetric positive
    definite.
    """
    theta, l = jnp.asarray(theta), jnp.asarray(l)
    n = l.shape[-1]
    if theta.shape[-1] != 3 * n:
        raise ScenarioError(f"theta must have 3n = {3 * n} entries, got {theta.shape[-1]}")
    pts = default_grid_points(n) if points is None else int(points)
    if pts < 2:
        raise ScenarioError(f"points must be an integer >= 2, got {points!r}")
    f = lambda t, ll: _extremes_one(t, ll, pts, int(rounds), int(starts))  # noqa: E731
    batch = jnp.broadcast_shapes(theta.shape[:-1], l.shape[:-1])
    theta = jnp.broadcast_to(theta, batch + theta.shape[-1:]).reshape((-1, 3 * n))
    l = jnp.broadcast_to(l, batch + l.shape[-1:]).reshape((-1, n))
    vmax, vmin, qmax, qmin = jax.vmap(f)(theta, l)
    return InertiaExtremes(vmax.reshape(batch), vmin.reshape(batch),
                           qmax.reshape(batch + (n,)), qmin.reshape(batch + (n,)))


def sup_inertia_eig(arm: PlanarArm, **kwargs):
    """``sup_q sigma_max(H(q))`` (kg m², shape ``(...)``) of the arm (payload folded in), by
    :func:`inertia_extremes` (grid plus local refinement; ``kwargs`` as there)."""
    return inertia_extremes(theta_from_arm(arm), arm.l, **kwargs).lam_max


__all__ = [
    "PlanarArm", "planar_arm", "arm_n", "validate_arm", "THREE_LINK",
    "effective_last_link", "theta_components", "theta_from_arm", "theta_after_step",
    "arm_from_plant", "theta_to_paper", "theta_from_paper",
    "ArmTrig", "arm_trig", "cumulative", "reverse_cumulative", "differences", "relative",
    "end_effector_terms", "camera_angle_terms", "tip_jacobian_terms",
    "Moments", "moments", "absolute_inertia_terms", "inertia_terms", "inertia_apply_terms",
    "coriolis_terms", "coriolis_apply_terms", "gravity_terms", "potential_energy_terms",
    "kinetic_energy_terms", "dynamics_terms", "solve_spd_terms", "forward_dynamics_terms",
    "regressor_terms", "regressor_apply", "regressor_transpose_apply", "friction_terms",
    "project_terms", "reconstruct_terms", "image_jacobian_terms", "image_jacobian_rate_terms",
    "inertia", "coriolis", "gravity", "inverse_dynamics", "regressor", "forward_dynamics",
    "friction", "kinetic_energy", "potential_energy", "end_effector", "tip_jacobian",
    "project", "image_jacobian", "object_jacobian", "object_jacobian_rate",
    "image_jacobian_rate", "hcg",
    "InertiaExtremes", "default_grid_points", "inertia_extremes", "sup_inertia_eig",
]
