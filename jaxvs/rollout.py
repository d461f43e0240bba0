"""Rollout: ``lax.scan`` over the closed-loop step, with streaming metrics (SPEC §8).

A run of any length costs O(1) memory in time when no trajectory is kept: the summary
metrics are accumulated inside the scan. A diverged run is frozen at its last good state
(and later steps integrate a harmless copy of the initial state), so that it neither
produces NaN nor spoils the other runs of a batch or their gradients.
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
from jax import lax

from ._pytree import pytree_dataclass
from .closed_loop import State, derive, materialize, rhs
from .integrators import INTEGRATORS
from .errors import ScenarioError
from .scenario import Scenario, is_concrete, validate
from .status import Status, describe_status  # noqa: F401 (re-exported)
from .target import position_terms

# Failure reasons (bit flags of ``Metrics.status``), kept under their old names.
NONFINITE, OVERSPEED, SINGULAR = int(Status.NONFINITE), int(Status.OVERSPEED), int(Status.SINGULAR)


@pytree_dataclass
class Metrics:
    """Summary of one run, accumulated inside the scan.

    ``ise`` = ∫|e|² dt (px² s), ``effort`` = ∫|tau|² dt (N² m² s), ``zone_penalty`` =
    ∫ max(0, r - |d|)² dt (m² s), all by the left-rectangle rule over steps; ``max_err`` =
    max |e| (px) over ``t >= transient``; ``min_clearance`` = min |d| (m); ``max_tau`` =
    max |tau_i| (N m); ``param_error`` = |theta^(T) - theta| / |theta|; ``status`` = failure
    bit mask (0 = ok, see :func:`describe_status`); ``t_fail`` = time of failure (s, +inf if
    none). Quantities stop accumulating when a run fails.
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


@pytree_dataclass
class Rollout:
    """Result of :func:`simulate`. Trajectory fields have a leading axis over saved times
    ``t = 0, k dt, 2k dt, …`` (``k = save_every``; length 0 when ``save_every=0``); samples
    after a failure are NaN. ``q``, ``dq`` (rad, rad/s), ``theta_hat`` (7), ``xi`` image (px),
    ``xi_err`` image error ``xi_r - xi`` (px), ``xi_o`` impedance output (px), ``ee`` end
    effector and ``target`` object positions (m), ``tau`` (N m), ``clearance`` |d| (m)."""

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
    final: State
    metrics: Metrics


def _cast(sc: Scenario) -> Scenario:
    dtype = jnp.dtype(sc.dtype)
    return jax.tree_util.tree_map(lambda a: jnp.asarray(a, dtype), sc)


def initial_state(sc: Scenario, noise=(0.0, 0.0)):
    """Flat initial state (SPEC §8): ``q0, dq0, theta_hat0, z' = 0, xi_o = 0`` and ``z`` the
    object position reconstructed from the first measured image (noise ``noise`` px) with the
    controller's camera model (SPEC §4, revision 2)."""
    from .camera import reconstruct_object, project
    zero = jnp.zeros_like(sc.q0[0])
    ox, oy = position_terms(sc.path, zero)
    xi = project(sc.plant, sc.camera, sc.q0, jnp.stack([ox, oy], -1)) + jnp.stack(noise, -1)
    z = reconstruct_object(sc.plant, sc.camera_model, sc.q0, xi)
    th = tuple(sc.theta_hat0[i] for i in range(7))
    return (sc.q0[0], sc.q0[1], sc.dq0[0], sc.dq0[1], *th, z[0] + zero, z[1] + zero, zero, zero,
            zero, zero, zero, zero)


def simulate(scenario: Scenario, *, save_every: int = 1, key=None, checkpoint_every: int = 0):
    """Run the closed loop of ``scenario``; returns a :class:`Rollout`.

    ``save_every``: keep every k-th sample of the trajectory (0: none). ``key``: a PRNG key
    for the image noise (needed only when ``pixel_noise > 0``; noise at step ``i`` is drawn
    from ``fold_in(key, i)``). ``checkpoint_every``: when > 0 and no trajectory is saved,
    the scan is split into chunks of this many steps that are rematerialised under reverse
    mode (memory ~ ``n_steps / c + c`` states instead of ``n_steps``); when saving, chunks are
    the save intervals.

    Works under ``jax.vmap`` over any array leaf, under ``jax.grad``/``jax.jvp``, and inside
    ``jax.jit``; concrete scenarios are validated first.
    """
    if not isinstance(save_every, int) or save_every < 0:
        raise ValueError(f"save_every must be an integer >= 0, got {save_every!r}")
    if not isinstance(checkpoint_every, int) or checkpoint_every < 0:
        raise ValueError(f"checkpoint_every must be an integer >= 0, got {checkpoint_every!r}")
    if is_concrete(scenario):
        validate(scenario)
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
    der = derive(sc)
    integrate = INTEGRATORS[sc.integrator]
    inf = jnp.asarray(jnp.inf, dtype)

    def noise_at(i):
        if key is None:
            return (0.0, 0.0)
        w = jax.random.normal(jax.random.fold_in(key, i), (2,), dtype) * sc.pixel_noise
        return (w[0], w[1])

    x0 = initial_state(sc, noise_at(0))

    def step(carry, i):
        x, acc = carry
        t = i.astype(dtype) * dt
        noise = noise_at(i)
        alive = acc["status"] == 0
        x_in = tuple(jnp.where(alive, a, b) for a, b in zip(x, x0))
        xn, out = integrate(lambda y, s: rhs(sc, der, y, s, noise), x_in, t, dt)
        finite = functools.reduce(jnp.logical_and, [jnp.isfinite(a) for a in xn])
        code = (jnp.where(finite, 0, NONFINITE)
                | jnp.where(jnp.maximum(jnp.abs(xn[2]), jnp.abs(xn[3])) > sc.max_joint_speed,
                            OVERSPEED, 0)
                | jnp.where(jnp.abs(out.det_rel) < sc.min_det_rel, SINGULAR, 0))
        code = materialize(code, t)  # computed once, not in each of the 19 selects below
        ok = alive & (code == 0)
        x = tuple(jnp.where(ok, a, b) for a, b in zip(xn, x))
        acc = _accumulate(acc, out, t, dt, alive, sc)
        acc["status"] = jnp.where(alive, code, acc["status"]).astype(jnp.int32)
        acc["t_fail"] = jnp.where(alive & (code != 0), t, acc["t_fail"])
        return (x, acc), None

    def sample(x, out, alive, t):
        nan = jnp.asarray(jnp.nan, dtype)
        m = lambda v: jnp.where(alive, v, nan)  # noqa: E731
        vec = lambda *c: jnp.stack([m(a) for a in c], -1)  # noqa: E731
        return dict(t=t, q=vec(x[0], x[1]), dq=vec(x[2], x[3]), theta_hat=vec(*x[4:11]),
                    xi=vec(*out.xi), xi_err=vec(*out.e), xi_o=vec(x[15], x[16]),
                    ee=vec(*out.ee), target=vec(*out.target), tau=vec(*out.tau),
                    clearance=m(out.clearance))

    def run(carry, i0, length):
        """``length`` steps from step index ``i0`` without outputs."""
        return lax.scan(step, carry, i0 + jnp.arange(length, dtype=jnp.int32))[0]

    def observe(carry, i):
        """Outputs at the state of ``carry`` (step index ``i``) and whether it is alive."""
        t = i.astype(dtype) * dt
        return rhs(sc, der, carry[0], t, noise_at(i))[1], carry[1]["status"] == 0, t

    acc0 = dict(ise=jnp.zeros((), dtype), effort=jnp.zeros((), dtype),
                zone_penalty=jnp.zeros((), dtype), max_err2=jnp.zeros((), dtype),
                min_clearance=inf, max_tau=jnp.zeros((), dtype),
                status=jnp.zeros((), jnp.int32), t_fail=inf)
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
        traj = _empty_trajectory(dtype)
    carry = run(carry, jnp.int32(n_chunks * chunk), tail)
    out_end, alive_end, t_end = observe(carry, jnp.int32(n))
    x, acc = carry
    acc = _accumulate(acc, out_end, t_end, 0.0, alive_end, sc)

    theta = jnp.stack(der.theta)
    theta_hat = jnp.stack(x[4:11])
    max_err = jnp.sqrt(acc.pop("max_err2"))
    metrics = Metrics(param_error=jnp.linalg.norm(theta_hat - theta) / jnp.linalg.norm(theta),
                      max_err=max_err, **acc)
    return Rollout(final=State.from_flat(x), metrics=metrics, **traj)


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


def _empty_trajectory(dtype):
    z = lambda *s: jnp.zeros((0, *s), dtype)  # noqa: E731
    return dict(t=z(), q=z(2), dq=z(2), theta_hat=z(7), xi=z(2), xi_err=z(2), xi_o=z(2),
                ee=z(2), target=z(2), tau=z(2), clearance=z())

