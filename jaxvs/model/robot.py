"""The arm interface: what the closed loop and a controller know about an arm (docs/model.md
§1–§3, §14).

Two objects per arm kind:

- the **true plant** (:class:`Arm`): :class:`jaxvs.Plant` (the paper's two links, closed
  forms) or :class:`jaxvs.PlanarArm` (n links). It holds the physical parameters, gives the
  true parameter vector ``theta`` (:meth:`Arm.theta_terms`) and the arm's **model**
  (:meth:`Arm.model`);
- the **model** (:class:`ArmModel`): the known kinematics (link lengths, gravity) and the
  dynamics as linear functions of a parameter vector (Property 3.2), so the same object
  evaluates the true plant (with ``theta``) and a controller's model (with ``theta^``):
  :class:`jaxvs.model.two_link.TwoLinkModel` (the paper's closed forms) and
  :class:`jaxvs.model.planar.model.PlanarModel` (the general planar arm). The closed loop
  calls its methods and never asks which kind it holds.

The model's methods work in the loop's component form (a vector is a tuple of scalar arrays,
a matrix a nested tuple ``A[row][col]``, ``tr`` the arm's trigonometry from :meth:`trig`);
the ``*_array`` helpers and :class:`jaxvs.Observation`'s methods give the same in arrays.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from .._pytree import pairs


class Arm:
    """The interface of a true plant (:class:`jaxvs.Plant`, :class:`jaxvs.PlanarArm`)."""

    @property
    def n(self) -> int:
        """Number of joints (static)."""
        raise NotImplementedError

    @property
    def n_params(self) -> int:
        """Length of the parameter vector ``theta`` (7 for the paper's arm, 3n otherwise)."""
        raise NotImplementedError

    def theta_terms(self) -> tuple:
        """The true parameters ``theta`` as a tuple of components."""
        raise NotImplementedError

    def theta_step_terms(self) -> tuple:
        """``theta`` once the payload step is added (``t >= payload_time``, §11)."""
        raise NotImplementedError

    def model(self) -> "ArmModel":
        """The arm's :class:`ArmModel` (loop form): known kinematics, dynamics in ``theta``."""
        raise NotImplementedError

    def check(self, field: str = "plant") -> "Arm":
        """Static checks of the arm's own fields beyond the shape and value tables (``SHAPES``,
        ``RULES``), raising :class:`~jaxvs.errors.ScenarioError` that names ``field``;
        returns the arm. Default: none."""
        return self

    def link_lengths(self):
        """The link lengths ``(..., n)`` (m), base to tip (NumPy float64 for NumPy leaves):
        what host-side geometry (reach, drawn links) needs."""
        raise NotImplementedError

    def theta(self):
        """``theta``, shape ``(..., n_params)``."""
        return jnp.stack(jnp.broadcast_arrays(*self.theta_terms()), -1)


class ArmModel:
    """The interface of an arm's model in the loop's component form (module docstring)."""

    @property
    def n(self) -> int:
        """Number of joints (static)."""
        raise NotImplementedError

    # --- kinematics and camera (docs/model.md §1, §3) ------------------------------------
    def trig(self, q):
        """The trigonometry of the joints ``q`` (n-tuple, rad) the other methods take."""
        raise NotImplementedError

    def tip(self, tr):
        """End effector (= camera) position ``p(q)`` (pair, m)."""
        raise NotImplementedError

    def camera_angle(self, tr):
        """``(cos phi, sin phi)`` of the camera angle."""
        raise NotImplementedError

    def project(self, kc, tr, p, s):
        """Image ``xi = k_c R(phi)^T (s - p)`` (eq. 5, pair, px)."""
        raise NotImplementedError

    def reconstruct(self, kc, tr, p, xi):
        """Object position ``p + R(phi) xi / k_c`` (pair, m) from an image point."""
        raise NotImplementedError

    def image_jacobian(self, kc, tr, xi):
        """``J = d xi / d q`` at image point ``xi``: nested ``J[row][col]`` (2 × n, px/rad)."""
        raise NotImplementedError

    def image_jacobian_rate(self, kc, tr, dq, dxi):
        """``J'`` along ``q'`` and the image rate ``xi'``: nested (2 × n, px/s/rad)."""
        raise NotImplementedError

    def jacobian_det(self, kc, tr, xis):
        """The Jacobian's ``det`` at the images ``xis`` (a tuple of pairs) in the form
        :meth:`det_relative` takes (for a law that does not compute it)."""
        raise NotImplementedError

    def det_relative(self, det, kc):
        """The Jacobian measure the run records and checks (docs/model.md §8.5), from the
        ``det`` of :meth:`reference`."""
        raise NotImplementedError

    # --- dynamics in a parameter vector (docs/model.md §2, §14) -------------------------
    def forward_dynamics(self, th, tr, dq, tau):
        """``q'' = H^-1 (tau - C q' - g)`` (eq. 2) with parameters ``th``."""
        raise NotImplementedError

    def friction(self, Fv, Fc, dq):
        """Joint friction ``F_v q' + F_c tanh(q' / 0.01)`` (n-tuple, N m)."""
        raise NotImplementedError

    def gravity(self, th, tr):
        """``g(q)`` with parameters ``th`` (n-tuple, N m)."""
        raise NotImplementedError

    def inertia(self, th, tr):
        """``H(q)`` with parameters ``th``, nested n × n (kg m²)."""
        raise NotImplementedError

    def coriolis(self, th, tr, dq):
        """``C(q, q')`` in Christoffel form with parameters ``th``, nested n × n."""
        raise NotImplementedError

    def regressor(self, tr, dq, qa, qb):
        """``Y(q, q', qa, qb)`` as a dense nested n × n_params tuple (Property 3.2)."""
        raise NotImplementedError

    # --- the paper's law on this arm (docs/model.md §6, §7, §10, §12) -------------------
    def reference(self, Lambda, kc, tr, q, dq, xi, e, dxo, ddxo, v, dv, pattern: bool):
        """``(qr', qr'', det)`` of eq. (14)–(17) (the least-squares law of §10 for a
        pattern): ``xi``, ``e`` a pair each, or tuples of pairs with ``pattern``."""
        raise NotImplementedError

    def gain_form(self, name, value):
        """A gain matrix of the paper's law in the form this model's stages take."""
        raise NotImplementedError


    # --- the paper's law's stages on this arm (docs/model.md §6, §7, §12) ----------------
    def adaptive_torque(self, K, tr, dq, dqr, ddqr, th):
        """``tau = K nu' + Y theta^`` (eq. 15) and the regressor rows: ``(tau, nu', rows)``."""
        raise NotImplementedError

    def adaptation(self, Gamma, L, rows, nu, th):
        """``theta^' = Gamma Y^T nu' - L theta^`` (eq. 18), from :meth:`adaptive_torque`'s
        rows."""
        raise NotImplementedError

    def adaptation_input(self, Gamma, rows, nu):
        """``Gamma Y^T nu'`` (what a digital controller may hold over a tick, §11)."""
        raise NotImplementedError

    def leakage(self, L, th):
        """``L theta^``, the sigma-modification's leakage."""
        raise NotImplementedError

    def ibvs_torque(self, K, tr, dq, dqr, th):
        """IBVS ``tau = K (qr' - q') + g(q; theta^)`` (§12): ``(tau, nu')``."""
        raise NotImplementedError


def dense(rows, like):
    """A nested tuple with ``None`` structural zeros made dense (zeros like ``like``)."""
    zero = jnp.zeros_like(like)
    return tuple(tuple(zero if y is None else y for y in r) for r in rows)


def _vec(parts):
    return jnp.stack(jnp.broadcast_arrays(*parts), -1)


def stack(parts):
    """The components ``parts`` stacked on a new trailing axis: a JAX array if any is one,
    NumPy float64 otherwise (the form of a kind's host-side values)."""
    if any(isinstance(p, jax.Array) for p in parts):
        return _vec(parts)
    return np.stack(np.broadcast_arrays(*(np.asarray(p, dtype=np.float64) for p in parts)), -1)


def hcg(arm: Arm, q, dq):
    """``(H, C, g)`` of the arm ``arm`` (any :class:`Arm`: the paper's closed forms for a
    :class:`jaxvs.Plant`, docs/model.md §2; §14's for a :class:`jaxvs.PlanarArm`) at the true
    parameters and ``(q, q')`` (..., n) each: shapes ``(..., n, n)``, ``(..., n, n)``,
    ``(..., n)`` (kg m², kg m²/s, N m); ``C`` in Christoffel form. From the arm's
    :class:`ArmModel` (:meth:`ArmModel.inertia`, :meth:`ArmModel.coriolis`,
    :meth:`ArmModel.gravity`)."""
    model, th = arm.model(), arm.theta_terms()
    q, dq = jnp.asarray(q), jnp.asarray(dq)
    tr = model.trig(pairs(q))
    mat = lambda rows: jnp.stack([_vec(r) for r in rows], -2)  # noqa: E731
    return (mat(model.inertia(th, tr)), mat(model.coriolis(th, tr, pairs(dq))),
            _vec(model.gravity(th, tr)))
