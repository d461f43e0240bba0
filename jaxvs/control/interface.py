"""The controller interface: a control law is an object (docs/guides/custom_controller.md).

A law is a subclass of :class:`Controller`: a frozen dataclass pytree (like an
``equinox.Module``) whose fields are its gains, array leaves that ``vmap``, ``grad``, grid
axes, uncertainty models and the tuner address by name (``controller.Kp``), and whose
structure (the class, fields made with :func:`jaxvs.static_field`) is static. It has methods
for

- its own initial state, :meth:`Controller.init` (any pytree of arrays; ``()`` for none),
- its torque, :meth:`Controller.torque`, ``(n,)`` N m,
- its state's time derivative, :meth:`Controller.derivative` (the same pytree), or, for a
  discrete-time law (``discrete = True``), its tick update :meth:`Controller.update`,

each reading one bundle, the :class:`Observation` (joints, the measured image features, the
velocity filter's estimates, the impedance filter's reference and rates, the image Jacobians
and their rates, the fictitious force, time, and the controller's model of the arm). The
harness runs the law in the continuous loop (RK4 over the whole state) and in the digital
loop (the scenario's ``control_update`` form applied to the law's state, or its own
:meth:`~Controller.update`), batched, differentiable and with the realistic hardware, exactly
as the paper's law (:class:`jaxvs.AdaptiveLaw`), which is an instance of the same interface.

Inside the loop the harness works on components (a vector is a tuple of scalar arrays, so a
batch is a set of contiguous vectors; :mod:`jaxvs._speed`); :class:`Reading` is the bundle in
that form. A law written with ordinary ``jnp`` arrays gets its :class:`Observation` built from
the :class:`Reading` by :func:`observe` (the default :meth:`Controller.step_terms`); the
shipped laws override the ``*_terms`` methods with the scalar-form stages of the paper's
equations (a speed device: the results are those of the array form, to rounding).
"""

from __future__ import annotations
from jax import Array

from typing import Any, NamedTuple

import jax
import jax.numpy as jnp

from .._pytree import Module, pytree_dataclass, static_field
from ..errors import ControllerError
from ..model.camera import rotate_t


class Reading(NamedTuple):
    """What a law reads at one evaluation, in the loop's component form (pairs are tuples of
    two scalar arrays, n-tuples one per joint).

    ``t`` s; ``q``, ``dq`` (n-tuples, rad, rad/s); ``tr`` the arm's trigonometry of ``q``;
    ``xi`` the measured image (a pair; a tuple of ``m`` pairs with a pattern, px); ``e`` the
    image error ``xi_d + xi_o - xi`` in the same form; ``xi_d`` the desired image(s);
    ``xi_o``, ``dxi_o``, ``ddxi_o`` the impedance filter's output and rates (pairs, px, px/s,
    px/s²); ``v_hat``, ``dv_hat`` the velocity filter's estimates (pairs, m/s, m/s²);
    ``f_img`` the fictitious force in the image plane (pair); ``arm`` the
    :class:`~jaxvs.model.robot.ArmModel`; ``kc`` the controller's camera gain (px/m);
    ``n_points`` (static) 0 for the paper's single point, ``m`` for a pattern.
    """

    t: Any
    q: tuple
    dq: tuple
    tr: Any
    xi: tuple
    e: tuple
    xi_d: tuple
    xi_o: tuple
    dxi_o: tuple
    ddxi_o: tuple
    v_hat: tuple
    dv_hat: tuple
    f_img: tuple
    arm: Any
    kc: Any
    n_points: int


def _vec(parts):
    return jnp.stack(jnp.broadcast_arrays(*parts), -1)


def _mat(rows):
    return jnp.stack([_vec(r) for r in rows], -2)


def _dot(row, x):
    out = row[0] * x[0]
    for a, b in zip(row[1:], x[1:]):
        out = out + a * b
    return out


@pytree_dataclass
class Observation:
    """The bundle a law reads (one run's shapes; ``n`` joints, ``m`` image points: ``m = 1``
    for the paper's single point). Every image quantity is stacked point by point,
    ``(x_1, y_1, x_2, y_2, ...)``, so ``J.T @ e`` is the natural product.

    The fields (docs/guides/custom_controller.md has them as a table):

    - ``t``: () time, s.
    - ``q``, ``dq``: (n,) joint angles (rad) and rates (rad/s), as the controller reads them
      (with a digital controller: at the tick).
    - ``xi``: (2m,) measured image features, px: the camera's frame as delivered (possibly
      delayed, noisy and quantised, docs/model.md §11).
    - ``xi_d``: (2m,) desired image features, px.
    - ``xi_o``, ``dxi_o``, ``ddxi_o``: (2,) the impedance filter's output and its rates (px,
      px/s, px/s²; eq. 10); the reference image is :attr:`xi_r` ``= xi_d + xi_o`` (each
      point).
    - ``e``: (2m,) image error ``xi_r - xi`` (px, eq. 11).
    - ``v_hat``, ``dv_hat``: (2,) the velocity filter's estimates of the object's velocity
      and acceleration (m/s, m/s², eq. 13).
    - ``J``: (2m, n) image Jacobian ``d xi / d q`` at the measured image, with the
      controller's camera model (px/rad); ``J_o``: (2m, 2) ``d xi / d s_o`` (px/m).
    - ``dJ``, ``dJ_o``: their total time derivatives along ``(q', v_hat)`` (the image rate
      estimated as ``J q' + J_o v_hat``, eq. 7).
    - ``f_img``: (2,) the fictitious force in the image plane, ``J_o F`` (eq. 1, 10).
    - ``kc``: () the controller's camera gain ``alpha f / Z`` (px/m).
    - ``model``: the controller's model of the arm (:class:`~jaxvs.model.robot.ArmModel`:
      the known link lengths and gravity; the dynamics take a parameter vector): see
      :meth:`gravity`, :meth:`inertia`, :meth:`coriolis`, :meth:`regressor`.
    - ``n``, ``m``: (static) joints and image points.
    """

    t: Array
    q: Array
    dq: Array
    xi: Array
    xi_d: Array
    xi_o: Array
    dxi_o: Array
    ddxi_o: Array
    e: Array
    v_hat: Array
    dv_hat: Array
    J: Array
    J_o: Array
    dJ: Array
    dJ_o: Array
    f_img: Array
    kc: Array
    model: Any
    tr: Any = None
    n: int = static_field(default=2)
    m: int = static_field(default=1)

    def __getattr__(self, name):  # only for names that are not fields, properties or methods
        if name.startswith("__"):
            raise AttributeError(name)
        have = [f.name for f in __import__("dataclasses").fields(self)] + [
            "xi_r", "dxi_r", "ddxi_r", "de_hat", "gravity(theta)", "inertia(theta)",
            "coriolis(theta)", "regressor(qa, qb)"]
        raise ControllerError(f"the law reads obs.{name}, which the observation does not have; "
                              f"an Observation has: {', '.join(have)} "
                              f"(docs/guides/custom_controller.md)")

    @property
    def xi_r(self):
        """(2m,) the reference image ``xi_d + xi_o`` (px)."""
        return self.xi_d + jnp.tile(self.xi_o, self.m)

    @property
    def dxi_r(self):
        """(2m,) the reference image's rate (px/s)."""
        return jnp.tile(self.dxi_o, self.m)

    @property
    def ddxi_r(self):
        """(2m,) the reference image's acceleration (px/s²)."""
        return jnp.tile(self.ddxi_o, self.m)

    @property
    def de_hat(self):
        """(2m,) the estimated error rate ``xi_r' - J q' - J_o v_hat`` (px/s, eq. 14)."""
        return self.dxi_r - self.J @ self.dq - self.J_o @ self.v_hat

    def _parts(self, v):
        return tuple(v[..., i] for i in range(v.shape[-1]))

    def gravity(self, theta):
        """``g(q; theta)`` (n,) N m: the gravity torques of the controller's model with the
        parameter vector ``theta`` (7 for the paper's arm, 3n for a planar arm)."""
        return _vec(self.model.gravity(self._parts(jnp.asarray(theta)), self.tr))

    def inertia(self, theta):
        """``H(q; theta)`` (n, n) kg m²."""
        return _mat(self.model.inertia(self._parts(jnp.asarray(theta)), self.tr))

    def coriolis(self, theta):
        """``C(q, q'; theta)`` (n, n), Christoffel form."""
        return _mat(self.model.coriolis(self._parts(jnp.asarray(theta)), self.tr,
                                        self._parts(self.dq)))

    def regressor(self, qa, qb):
        """``Y(q, q', qa, qb)`` (n, p) with ``Y theta = H qa + C(q, q') qb + g``
        (Property 3.2); ``qa``, ``qb`` (n,)."""
        return _mat(self.model.regressor(self.tr, self._parts(self.dq),
                                         self._parts(jnp.asarray(qa)),
                                         self._parts(jnp.asarray(qb))))


def observe(rd: Reading) -> Observation:
    """The :class:`Observation` (arrays) of a :class:`Reading` (components)."""
    arm, kc, tr = rd.arm, rd.kc, rd.tr
    pattern = rd.n_points > 0
    xis = rd.xi if pattern else (rd.xi,)
    es = rd.e if pattern else (rd.e,)
    xds = rd.xi_d if pattern else (rd.xi_d,)
    c, s = arm.camera_angle(tr)
    jov = rotate_t(c, s, kc * rd.v_hat[0], kc * rd.v_hat[1])      # J_o v_hat
    dphi = functools_sum(rd.dq)
    Js, dJs = [], []
    for xi in xis:
        J = arm.image_jacobian(kc, tr, xi)
        dxi = (_dot(J[0], rd.dq) + jov[0], _dot(J[1], rd.dq) + jov[1])
        Js += list(J)
        dJs += list(arm.image_jacobian_rate(kc, tr, rd.dq, dxi))
    m = len(xis)
    Jo = ((kc * c, kc * s), (-kc * s, kc * c))
    dJo = ((-kc * dphi * s, kc * dphi * c), (-kc * dphi * c, -kc * dphi * s))
    flat = lambda ps: _vec([a for p in ps for a in p])  # noqa: E731
    return Observation(
        t=jnp.asarray(rd.t), q=_vec(rd.q), dq=_vec(rd.dq), xi=flat(xis), xi_d=flat(xds),
        xi_o=_vec(rd.xi_o), dxi_o=_vec(rd.dxi_o), ddxi_o=_vec(rd.ddxi_o), e=flat(es),
        v_hat=_vec(rd.v_hat), dv_hat=_vec(rd.dv_hat), J=_mat(Js), J_o=_mat(Jo * m),
        dJ=_mat(dJs), dJ_o=_mat(dJo * m), f_img=_vec(rd.f_img), kc=jnp.asarray(kc),
        model=arm, tr=tr, n=len(rd.q), m=m)


def functools_sum(xs):
    """Sum of a non-empty tuple of arrays (no leading zero)."""
    out = xs[0]
    for x in xs[1:]:
        out = out + x
    return out


def _zeros_like(tree):
    return jax.tree_util.tree_map(jnp.zeros_like, tree)


def _add(a, b):
    return jax.tree_util.tree_map(lambda x, y: x + y, a, b)


class Controller(Module):
    """Base of every control law (module docstring; docs/guides/custom_controller.md).

    Subclass it and write at least :meth:`torque`; a law with a state writes :meth:`init` and
    :meth:`derivative` (or, with ``discrete = True``, :meth:`update`). Fields are gains
    (array leaves; a NumPy or list default becomes a fresh array), or static with
    :func:`jaxvs.static_field`. Every method reads an :class:`Observation` and the law's own
    state, and works on one run's shapes: the harness adds ``vmap``.
    """

    #: True for a discrete-time law: its state advances by :meth:`update` once per control
    #: tick (it needs a digital controller, ``Scenario.control_period > 0``)
    discrete = False

    def init(self, obs: Observation):
        """The law's initial state at ``t = 0`` (any pytree of arrays; ``()``: none)."""
        return ()

    def torque(self, obs: Observation, state) -> Array:
        """The commanded joint torque ``(n,)`` N m."""
        raise NotImplementedError(f"{type(self).__name__} must define torque(self, obs, "
                                  f"state) -> (n,) joint torques")

    def derivative(self, obs: Observation, state):
        """The time derivative of the law's state (the same pytree as ``state``); default
        zeros (a constant state)."""
        return _zeros_like(state)

    def drift(self, state):
        """The part of :meth:`derivative` that keeps evolving inside a tick whose inputs are
        held (the ``"rk4_held"`` update form, docs/model.md §11: for the paper's law the
        sigma-modification's ``-L theta^``); default zeros, i.e. the whole derivative is
        held at its tick value."""
        return _zeros_like(state)

    def update(self, obs: Observation, state, dt):
        """A discrete-time law's state after one control tick of ``dt`` s (``discrete =
        True`` only)."""
        raise NotImplementedError(f"{type(self).__name__} sets discrete = True and must "
                                  f"define update(self, obs, state, dt)")

    def estimate(self, state):
        """The law's estimate of the arm's parameter vector ``theta`` (for the
        ``param_error`` metric), or None when it has none."""
        return None

    # --- the harness's side (component form); shipped laws override them for speed -------
    def loop_form(self, arm) -> "Controller":
        """This law as the loop holds it (once per run, outside the time loop); default
        itself. ``arm`` is the :class:`~jaxvs.model.robot.ArmModel`."""
        return self

    def init_terms(self, rd: Reading):
        """The initial state in the loop's form; default :meth:`init` of the
        :class:`Observation`, checked (:func:`check_state`)."""
        state = _call(self, "init", observe(rd))
        return check_state(self, state, observe(rd).q.dtype)

    def step_terms(self, rd: Reading, state, held: bool = False):
        """``(tau, rate, det)`` at one evaluation: the torque (an n-tuple), the state's rate
        (with ``held``: its held part, :meth:`derivative` minus :meth:`drift`; zeros for a
        discrete-time law) and the Jacobian measure's ``det`` (None: the harness computes
        it). The law's outputs are checked while the loop is traced, before anything
        compiles (:class:`~jaxvs.errors.ControllerError`)."""
        obs = observe(rd)
        tau = check_torque(self, _call(self, "torque", obs, state), obs)
        if self.discrete:
            rate = _zeros_like(state)
        else:
            rate = check_rate(self, _call(self, "derivative", obs, state), state, "derivative")
            if held:
                drift = check_rate(self, _call(self, "drift", state), state, "drift")
                rate = jax.tree_util.tree_map(lambda a, b: a - b, rate, drift)
        return tuple(tau[..., i] for i in range(tau.shape[-1])), rate, None

    def held_rate_terms(self, drive, state, arm):
        """The state's rate inside a held tick: the held ``drive`` plus :meth:`drift`."""
        return _add(drive, self.drift(state))

    def update_terms(self, rd: Reading, state, dt):
        """A discrete-time law's tick update in the loop's form (checked as a state)."""
        new = _call(self, "update", observe(rd), state, dt)
        return check_rate(self, new, state, "update")

    def state_view(self, state):
        """The law's state as users see it (vector leaves); default as it is."""
        return state

    def state_terms(self, state):
        """The inverse of :meth:`state_view`: the loop's form of a user-facing state."""
        return state

    def estimate_terms(self, state):
        """:meth:`estimate` of a loop-form state (an array, or None)."""
        return self.estimate(self.state_view(state))


def _name(law) -> str:
    return type(law).__name__


def _call(law, method, *args):
    """``law.method(*args)``, its missing definitions and failed reads named."""
    try:
        return getattr(law, method)(*args)
    except NotImplementedError as exc:
        raise ControllerError(str(exc)) from None
    except ControllerError:
        raise
    except (TypeError, ValueError, AttributeError, IndexError) as exc:
        raise ControllerError(f"{_name(law)}.{method} failed while the loop was traced: "
                              f"{type(exc).__name__}: {exc}") from exc


def _floating(x):
    return jnp.issubdtype(jnp.result_type(x), jnp.floating)


def check_torque(law, tau, obs: Observation):
    """The law's torque as an ``(n,)`` array of the run's dtype, or a
    :class:`~jaxvs.errors.ControllerError` naming what is wrong."""
    try:
        tau = jnp.asarray(tau)
    except (TypeError, ValueError) as exc:  # a str, an object, None (no return)
        raise ControllerError(f"{_name(law)}.torque must return an array of shape "
                              f"({obs.n},), got {type(tau).__name__}") from exc
    if tau.shape != (obs.n,):
        raise ControllerError(f"{_name(law)}.torque must return shape ({obs.n},) (one torque "
                              f"per joint, N m), got shape {tau.shape}")
    if tau.dtype != obs.q.dtype:
        raise ControllerError(f"{_name(law)}.torque must return the run's dtype {obs.q.dtype}, "
                              f"got {tau.dtype} (build constants from the observation or the "
                              f"law's gains, e.g. jnp.asarray(x, obs.q.dtype))")
    return tau


def check_state(law, state, dtype):
    """The law's initial state: a pytree of floating arrays of the run's dtype."""
    for leaf in jax.tree_util.tree_leaves(state):
        if not hasattr(leaf, "dtype") or not _floating(leaf) or jnp.result_type(leaf) != dtype:
            got = getattr(leaf, "dtype", type(leaf).__name__)
            raise ControllerError(f"{_name(law)}.init must return a pytree of {dtype} arrays "
                                  f"(the run's dtype), got a leaf of {got}")
    return state


def check_rate(law, rate, state, method):
    """``rate`` has the structure, shapes and dtypes of ``state``."""
    want = jax.tree_util.tree_structure(state)
    got = jax.tree_util.tree_structure(rate)
    if want != got:
        raise ControllerError(f"{_name(law)}.{method} must return the structure of the law's "
                              f"state {want}, got {got}")
    for a, b in zip(jax.tree_util.tree_leaves(rate), jax.tree_util.tree_leaves(state)):
        if jnp.shape(a) != jnp.shape(b) or jnp.result_type(a) != jnp.result_type(b):
            raise ControllerError(
                f"{_name(law)}.{method} must match the law's state leaf by leaf: a leaf of "
                f"shape {jnp.shape(b)} and dtype {jnp.result_type(b)} got shape "
                f"{jnp.shape(a)} and dtype {jnp.result_type(a)}")
    return rate
