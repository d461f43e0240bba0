"""Rollout: ``lax.scan`` over the closed-loop step, with streaming metrics (docs/model.md §8).

A run of any length costs O(1) memory in time when no trajectory is kept: the summary
metrics are accumulated inside the scan. A diverged run is frozen at its last good state
(and later steps integrate a harmless copy of the initial state), so that it neither
produces NaN nor spoils the other runs of a batch or their gradients.
"""

from __future__ import annotations

import dataclasses
import functools

import jax
import jax.numpy as jnp
from jax import lax

from ._fusion import materialize
from ._pytree import pytree_dataclass
from .closed_loop import State, derive, initial_state, rhs
from .errors import ScenarioError
from .integrators import INTEGRATORS
from .scenario import Scenario, check_unbatched, is_concrete, traced_validity, validate, \
    validate_static
from .status import Status, describe_status  # noqa: F401 (re-exported)

# Failure reasons (bit flags of ``Metrics.status``), kept under their old names.
NONFINITE, OVERSPEED, SINGULAR = int(Status.NONFINITE), int(Status.OVERSPEED), int(Status.SINGULAR)
INVALID_INPUT = int(Status.INVALID_INPUT)


@pytree_dataclass
class Metrics:
    """Summary of one run, accumulated inside the scan.

    ``ise`` = ∫|e|² dt (px² s), ``effort`` = ∫|tau|² dt (N² m² s), ``zone_penalty`` =
    ∫ max(0, r - |d|)² dt (m² s), all by the left-rectangle rule over steps; ``max_err`` =
    max |e| (px) over ``t >= transient`` (NaN when the run ends, or fails, before
    ``transient``); ``min_clearance`` = min |d| (m); ``max_tau`` = max |tau_i| (N m);
    ``param_error`` = |theta^(T) - theta| / |theta|; ``status`` = failure bit mask (0 = ok,
    see :class:`jaxvs.Status`); ``t_fail`` = time of failure (s, +inf if none). Quantities
    stop accumulating when a run fails; with ``Status.INVALID_INPUT`` every metric is NaN.
    """

    ise: object
    effort: object
    zone_penalty: object
    max_err: object
    min_clearance: object
    max_tau: object
    param_error: object
    status: object
    t_fail: object

    @property
    def diverged(self):
        """True where the run failed."""
        return self.status != 0


METRIC_NAMES = tuple(f.name for f in dataclasses.fields(Metrics))


@pytree_dataclass
class Rollout:
    """Result of :func:`simulate`. Trajectory fields have a leading axis over saved times
    ``t = 0, k dt, 2k dt, …`` (``k = save_every``; length 0 when ``save_every=0``); samples
    after a failure are NaN. ``q``, ``dq`` (rad, rad/s), ``theta_hat`` (7), ``xi`` image (px),
    ``xi_err`` image error ``xi_r - xi`` (px), ``xi_o`` impedance output (px), ``ee`` end
    effector and ``target`` object positions (m), ``tau`` (N m), ``clearance`` |d| (m),
    ``z``, ``dz`` velocity-filter state (m, m/s) and ``dxi_o`` (px/s), so that the whole
    state is saved (:meth:`states`); ``final``: the last :class:`~jaxvs.State` (vector
    view)."""

    t: object
    q: object
    dq: object
    theta_hat: object
    xi: object
    xi_err: object
    xi_o: object
    ee: object
    target: object
    tau: object
    clearance: object
    z: object
    dz: object
    dxi_o: object
    final: State
    metrics: Metrics

    def states(self) -> State:
        """The saved states as a :class:`~jaxvs.State` (vector view, leading time axis)."""
        return State(q=self.q, dq=self.dq, theta_hat=self.theta_hat, z=self.z, dz=self.dz,
                     xi_o=self.xi_o, dxi_o=self.dxi_o)


TRAJECTORY_FIELDS = tuple(f.name for f in dataclasses.fields(Rollout)
                          if f.name not in ("final", "metrics"))


def _cast(sc: Scenario) -> Scenario:
    dtype = jnp.dtype(sc.dtype)
    return jax.tree_util.tree_map(lambda a: jnp.asarray(a, dtype), sc)


def simulate(scenario: Scenario, *, save_every: int = 1, key=None, checkpoint_every: int = 0):
    """Run the closed loop of ``scenario``; returns a :class:`Rollout`.

    Args:
      scenario: the run (:class:`~jaxvs.Scenario`, unbatched: use ``jax.vmap`` or
        :mod:`jaxvs.studies` for batches).
      save_every: keep every k-th sample of the trajectory (0: none).
      key: a PRNG key for the image noise, needed when ``pixel_noise > 0``; the noise of step
        ``i`` is drawn from ``fold_in(key, i)``.
      checkpoint_every: when > 0 and no trajectory is saved, the scan is split into chunks of
        this many steps that are rematerialised under reverse mode (memory ~ ``n_steps / c +
        c`` states instead of ``n_steps``); when saving, chunks are the save intervals.

    Works under ``jax.vmap`` over any array leaf, under ``jax.grad``/``jax.jvp``, and inside
    ``jax.jit``. Static fields are always checked; concrete array values are validated
    first (:class:`~jaxvs.ScenarioError`), traced ones give ``Status.INVALID_INPUT``.
    """
    if isinstance(save_every, bool) or not isinstance(save_every, int) or save_every < 0:
        raise ValueError(f"save_every must be an integer >= 0, got {save_every!r}")
    if (isinstance(checkpoint_every, bool) or not isinstance(checkpoint_every, int)
            or checkpoint_every < 0):
        raise ValueError(f"checkpoint_every must be an integer >= 0, got {checkpoint_every!r}")
    validate_static(scenario)
    if is_concrete(scenario):
        check_unbatched(scenario)
        validate(scenario)
        if key is None and float(scenario.pixel_noise) > 0:
            raise ScenarioError("pixel_noise > 0 needs a key: simulate(sc, key=jax.random.key(0))"
                                " (without one the run would be noise-free)")
    if scenario.dtype == "float64" and not jax.config.jax_enable_x64:
        raise ScenarioError("dtype='float64' needs jax_enable_x64: call "
                            "jax.config.update('jax_enable_x64', True) first")
    return _simulate(_cast(scenario), key, save_every, checkpoint_every)


TRACE_COUNT = [0]  # number of times the closed loop was traced (for recompilation checks)


@functools.partial(jax.jit, static_argnums=(2, 3))
def _simulate(sc: Scenario, key, save_every: int, checkpoint_every: int) -> Rollout:
    TRACE_COUNT[0] += 1
    dtype = jnp.dtype(sc.dtype)
    n, dt = sc.n_steps, sc.dt
    params = derive(sc)
    integrate = INTEGRATORS[sc.integrator]
    inf = jnp.asarray(jnp.inf, dtype)
    # Array values cannot be checked under tracing: a run with an invalid value (or noise
    # without a key) starts failed with INVALID_INPUT instead of producing numbers.
    valid = traced_validity(sc) & ((sc.pixel_noise <= 0) if key is None else True)

    def noise_at(i):
        if key is None:
            return (0.0, 0.0)
        w = jax.random.normal(jax.random.fold_in(key, i), (2,), dtype) * sc.pixel_noise
        return (w[0], w[1])

    x0 = initial_state(params, sc, noise_at(0))

    def step(carry, i):
        x, acc = carry
        t = i.astype(dtype) * dt
        noise = noise_at(i)
        alive = acc["status"] == 0
        x_in = jax.tree_util.tree_map(lambda a, b: jnp.where(alive, a, b), x, x0)
        xn, out = integrate(lambda y, s: rhs(params, y, s, noise), x_in, t, dt)
        finite = functools.reduce(jnp.logical_and,
                                  [jnp.isfinite(a) for a in jax.tree_util.tree_leaves(xn)])
        code = (jnp.where(finite, 0, NONFINITE)
                | jnp.where(jnp.maximum(jnp.abs(xn.dq[0]), jnp.abs(xn.dq[1]))
                            > sc.max_joint_speed, OVERSPEED, 0)
                | jnp.where(jnp.abs(out.det_rel) < sc.min_det_rel, SINGULAR, 0))
        code = materialize(code, t)  # computed once, not in each of the 19 selects below
        ok = alive & (code == 0)
        x = jax.tree_util.tree_map(lambda a, b: jnp.where(ok, a, b), xn, x)
        acc = _accumulate(acc, out, t, dt, alive, sc)
        acc["status"] = jnp.where(alive, code, acc["status"]).astype(jnp.int32)
        acc["t_fail"] = jnp.where(alive & (code != 0), t, acc["t_fail"])
        return (x, acc), None

    def sample(x, out, alive, t):
        nan = jnp.asarray(jnp.nan, dtype)
        m = lambda v: jnp.where(alive, v, nan)  # noqa: E731
        vec = lambda c: jnp.stack([m(a) for a in c], -1)  # noqa: E731
        return dict(t=t, q=vec(x.q), dq=vec(x.dq), theta_hat=vec(x.theta_hat), xi=vec(out.xi),
                    xi_err=vec(out.e), xi_o=vec(x.xi_o), ee=vec(out.ee),
                    target=vec(out.target), tau=vec(out.tau), clearance=m(out.clearance),
                    z=vec(x.z), dz=vec(x.dz), dxi_o=vec(x.dxi_o))

    def run(carry, i0, length):
        """``length`` steps from step index ``i0`` without outputs."""
        return lax.scan(step, carry, i0 + jnp.arange(length, dtype=jnp.int32))[0]

    def observe(carry, i):
        """Outputs at the state of ``carry`` (step index ``i``) and whether it is alive."""
        t = i.astype(dtype) * dt
        return rhs(params, carry[0], t, noise_at(i))[1], carry[1]["status"] == 0, t

    acc0 = dict(ise=jnp.zeros((), dtype), effort=jnp.zeros((), dtype),
                zone_penalty=jnp.zeros((), dtype), max_err2=jnp.full((), -1.0, dtype),
                min_clearance=inf, max_tau=jnp.zeros((), dtype),
                status=jnp.where(valid, 0, INVALID_INPUT).astype(jnp.int32),
                t_fail=jnp.where(valid, inf, 0.0).astype(dtype))
    carry = (x0, acc0)
    chunk = save_every or checkpoint_every or n
    n_chunks, tail = divmod(n, chunk)

    def chunk_fn(carry, c):
        s = sample(carry[0], *observe(carry, c * chunk)) if save_every else None
        return run(carry, c * chunk, chunk), s

    if checkpoint_every:
        chunk_fn = jax.checkpoint(chunk_fn)
    if n_chunks == 1 and not save_every:
        carry = run(carry, jnp.int32(0), chunk)
    else:
        carry, samples = lax.scan(chunk_fn, carry, jnp.arange(n_chunks, dtype=jnp.int32))
    if save_every:  # the sample at step n_chunks * chunk closes the trajectory
        last = sample(carry[0], *observe(carry, jnp.int32(n_chunks * chunk)))
        traj = jax.tree_util.tree_map(lambda a, b: jnp.concatenate([a, b[None]]), samples, last)
    else:
        shapes = jax.eval_shape(lambda c: sample(c[0], *observe(c, jnp.int32(0))), carry)
        traj = jax.tree_util.tree_map(lambda s: jnp.zeros((0, *s.shape), s.dtype), shapes)
    carry = run(carry, jnp.int32(n_chunks * chunk), tail)
    out_end, alive_end, t_end = observe(carry, jnp.int32(n))
    x, acc = carry
    acc = _accumulate(acc, out_end, t_end, 0.0, alive_end, sc)

    theta = jnp.stack(params.theta)
    theta_hat = jnp.stack(x.theta_hat)
    m2 = acc.pop("max_err2")
    max_err = jnp.where(m2 >= 0, jnp.sqrt(jnp.maximum(m2, 0.0)), jnp.nan)
    metrics = Metrics(param_error=jnp.linalg.norm(theta_hat - theta) / jnp.linalg.norm(theta),
                      max_err=max_err, **acc)
    nan = jnp.asarray(jnp.nan, dtype)
    metrics = metrics.replace(**{k: jnp.where(valid, getattr(metrics, k), nan)
                                 for k in METRIC_NAMES if k not in ("status", "t_fail")})
    return Rollout(final=x.stacked(), metrics=metrics, **traj)


def _accumulate(acc, out, t, dt, alive, sc):
    """Fold one observation (the state at time ``t``, weight ``dt``) into the metrics."""
    e2 = out.e[0] ** 2 + out.e[1] ** 2
    tau2 = out.tau[0] ** 2 + out.tau[1] ** 2
    intr = jnp.maximum(sc.obstacle.r - out.clearance, 0.0)
    w = jnp.where(alive, dt, 0.0)
    acc = dict(acc)
    acc["ise"] = acc["ise"] + w * e2
    acc["effort"] = acc["effort"] + w * tau2
    acc["zone_penalty"] = acc["zone_penalty"] + w * intr * intr
    in_window = alive & (t >= sc.transient)
    acc["max_err2"] = jnp.where(in_window, jnp.maximum(acc["max_err2"], e2), acc["max_err2"])
    acc["min_clearance"] = jnp.where(alive, jnp.minimum(acc["min_clearance"], out.clearance),
                                     acc["min_clearance"])
    acc["max_tau"] = jnp.where(alive, jnp.maximum(acc["max_tau"], jnp.maximum(
        jnp.abs(out.tau[0]), jnp.abs(out.tau[1]))), acc["max_tau"])
    return acc
