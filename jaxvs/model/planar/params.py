"""The planar n-link arm's parameters (docs/model.md §14): the true plant
:class:`PlanarArm`, its validation, and its parameter vector ``theta`` (three per link,
``(m_i lc_i² + I_i, m_i lc_i, m_i)``, the tip payload folded into link n), with the maps to and
from the paper's 7-vector for two links."""

from __future__ import annotations
from jax.typing import ArrayLike

import jax
import jax.numpy as jnp
import numpy as np

from ..._pytree import array_field, pytree_dataclass
from ...errors import ScenarioError
from ..robot import Arm

# SPEC §14 three-link preset (link 3 carries the camera); SI units.
THREE_LINK = dict(l=(0.45, 0.35, 0.20), m=(23.9, 6.0, 2.5), lc=(0.091, 0.15, 0.08),
                  I=(1.27, 0.30, 0.04))


@pytree_dataclass
class PlanarArm(Arm):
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

    SHAPES = {k: ("n",) for k in ("l", "m", "lc", "I", "friction_viscous",
                                  "friction_coulomb")}
    # how a shape error names the arm (jaxvs.sim.validation; n links, p = 3n parameters)
    SHAPE_NOTE = "a planar arm of n = {n} links (3n = {p} parameters)"
    RULES = {**{k: "positive" for k in ("l", "m", "lc", "I")},
             **{k: "nonnegative" for k in ("gravity", "payload", "payload_step",
                                           "payload_time", "friction_viscous",
                                           "friction_coulomb")}}

    @property
    def n(self) -> int:
        """Number of links, the trailing axis of ``l`` (a Python int, also under jit/vmap)."""
        return int(np.shape(self.l)[-1])

    @property
    def n_params(self) -> int:
        """Length of ``theta``: 3n (docs/model.md §14)."""
        return 3 * self.n

    def theta_terms(self):
        """The 3n components of ``theta`` (:func:`theta_components`)."""
        return theta_components(self)

    def theta_step_terms(self):
        """The 3n components after the payload step (:func:`theta_after_step`)."""
        return theta_after_step(self)

    def theta(self):
        """``theta`` (..., 3n) (:func:`theta_from_arm`: NumPy float64 for NumPy leaves)."""
        return theta_from_arm(self)

    def model(self):
        """The :class:`~jaxvs.model.planar.model.PlanarModel` (link lengths, gravity)."""
        from .model import PlanarModel  # lazy: the model's stages import this module
        return PlanarModel(l=_parts(jnp.asarray(self.l)), g=self.gravity)

    def link_lengths(self):
        """``l`` (..., n) m (NumPy float64 for NumPy leaves)."""
        return _stack(_parts(self.l))

    def check(self, field: str = "plant") -> "PlanarArm":
        """:func:`validate_arm` (the link arrays' common length n >= 2 and their values)."""
        return validate_arm(self, field)


def arm_n(arm) -> int:
    """Number of joints of an arm (:attr:`jaxvs.model.robot.Arm.n`: the trailing axis of
    ``l`` for a :class:`PlanarArm`, 2 for a :class:`jaxvs.Plant`)."""
    return arm.n


def is_arm(plant) -> bool:
    """True for a :class:`PlanarArm`, False for the paper's :class:`jaxvs.Plant` (static: the
    plant kind is part of the program). Kept for callers outside the loop; the loop and the
    analyses call the arm's methods (:class:`~jaxvs.model.robot.Arm`) instead."""
    return isinstance(plant, PlanarArm)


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
    """``np.shape(v)``; a ragged sequence is a :class:`~jaxvs.ScenarioError` naming the field."""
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
        raise ScenarioError(f"{field} must be a jaxvs.PlanarArm, got "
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
            dtype_kind = np.asarray(raw).dtype.kind
            v = np.asarray(raw, dtype=np.float64)
        except (TypeError, ValueError):
            dtype_kind = "O"
        if dtype_kind not in "biuf":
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
