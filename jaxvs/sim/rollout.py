"""Rollout: ``lax.scan`` over the closed-loop step, with streaming metrics (docs/model.md §8).

A run of any length costs O(1) memory in time when no trajectory is kept: the summary
metrics are accumulated inside the scan. A diverged run is frozen at its last good state
(and later steps integrate a harmless copy of the initial state), so that it neither
produces NaN nor spoils the other runs of a batch or their gradients.
"""

from __future__ import annotations
from jax import Array

import dataclasses
import functools
from typing import Any

import jax
import numpy as np
import jax.numpy as jnp
from jax import lax

from .._checks import is_integer
from .._memory import ensure_room
from .._pytree import pytree_dataclass
from .._speed import TILE, finite_cotangents, keep, materialize_step, remat, spread, tiled
from ..errors import ScenarioError
from ..model.actuator import saturate_terms
from ..model.sensor import in_view_terms
from .closed_loop import State, derive, initial_state, plant_step, rhs, sense_obstacle
from .digital import (PlantState, controller_rhs, initial_buffer, observe_plant, read_frame,
                      tick)
from .integrators import Integrator
from .scenario import Scenario
from .status import Status, all_finite, describe_status  # noqa: F401 (re-exported)
from .validation import check_simulate_args, check_unbatched, is_concrete, traced_validity, \
    validate, validate_static

# Failure reasons (bit flags of ``Metrics.status``), kept under their old names.
NONFINITE, OVERSPEED, SINGULAR = int(Status.NONFINITE), int(Status.OVERSPEED), int(Status.SINGULAR)
INVALID_INPUT, OUT_OF_VIEW = int(Status.INVALID_INPUT), int(Status.OUT_OF_VIEW)


@pytree_dataclass
class Metrics:
    """Summary of one run, accumulated inside the scan.

    ``ise`` = ``∫|e|² dt`` (px² s), ``effort`` = ``∫|tau|² dt`` (N² m² s), ``zone_penalty``
    = ``∫ max(0, r - |d|)² dt`` (m² s), all by the left-rectangle rule over steps; ``max_err`` =
    max ``|e|`` (px) over ``t >= transient`` (NaN when the run ends, or fails, before
    ``transient``); ``min_clearance`` = min ``|d|`` (m); ``max_tau`` = max ``|tau_i|`` (N m);
    ``param_error`` = ``|theta^(T) - theta|`` / ``|theta|``; ``status`` = failure bit mask (0 = ok,
    see :class:`jaxvs.Status`); ``t_fail`` = time of failure (s, +inf if none). Quantities
    stop accumulating when a run fails: on an out-of-view failure the integrals cover the
    steps before ``t_fail`` and the extremes the states up to it (docs/model.md §8.4); with
    ``Status.INVALID_INPUT`` every metric is NaN.
    """

    ise: Array
    effort: Array
    zone_penalty: Array
    max_err: Array
    min_clearance: Array
    max_tau: Array
    param_error: Array
    status: Array
    t_fail: Array

    @property
    def diverged(self):
        """True where the run failed."""
        return self.status != 0


METRIC_NAMES = tuple(f.name for f in dataclasses.fields(Metrics))


@pytree_dataclass
class Rollout:
    """Result of :func:`simulate`. Trajectory fields have a leading axis over saved times
    ``t = 0, k dt, 2k dt, …`` (``k = save_every``; length 0 when ``save_every=0``); samples
    after a failure are NaN. ``q``, ``dq`` (rad, rad/s; n joints), ``theta_hat`` the law's
    parameter estimate (:meth:`jaxvs.Controller.estimate`: 7 entries, 3n for a planar arm,
    docs/model.md §14; none, shape ``(T, 0)``, for a law without one), ``controller`` the
    law's own state (its pytree with a leading time axis), ``xi`` image (px; the mean over a
    pattern's points), ``xi_err`` image error ``xi_r - xi`` (px; the RMS pair over a
    pattern's points), ``xi_o`` impedance output (px), ``ee`` end effector and ``target``
    object positions (m), ``tau`` (N m, n joints), ``clearance`` ``|d|`` (m),
    ``z``, ``dz`` velocity-filter state (m, m/s) and ``dxi_o`` (px/s), so that the whole
    state is saved (:meth:`states`); ``final``: the last :class:`~jaxvs.State` (vector
    view)."""

    t: Array
    q: Array
    dq: Array
    theta_hat: Array
    controller: Any
    xi: Array
    xi_err: Array
    xi_o: Array
    ee: Array
    target: Array
    tau: Array
    clearance: Array
    z: Array
    dz: Array
    dxi_o: Array
    final: State
    metrics: Metrics

    def states(self) -> State:
        """The saved states as a :class:`~jaxvs.State` (vector view, leading time axis)."""
        return State(q=self.q, dq=self.dq, controller=self.controller, z=self.z, dz=self.dz,
                     xi_o=self.xi_o, dxi_o=self.dxi_o)


# The trajectory's arrays (the law's own state, a pytree, is ``Rollout.controller``).
TRAJECTORY_FIELDS = tuple(f.name for f in dataclasses.fields(Rollout)
                          if f.name not in ("final", "metrics", "controller"))


def _cast(sc: Scenario) -> Scenario:
    dtype = jnp.dtype(sc.dtype)
    return jax.tree_util.tree_map(lambda a: jnp.asarray(a, dtype), sc)


# Runs per tile for a planar arm (docs/model.md §14): its larger per-run state (Gamma, L
# 3n × 3n, the pattern's points) keeps a tile in a core's cache at 128 runs; at 512 the
# three-link loop ran 1.3x slower (docs/model.md §14). The paper's arm keeps TILE.
ARM_TILE = 128


def simulate(scenario: Scenario, *, save_every: int = 1, key=None, checkpoint_every: int = 0,
             tile: int | None = None):
    """Run the closed loop of ``scenario``; returns a :class:`Rollout`.

    Args:
      scenario: the run (:class:`~jaxvs.Scenario`, unbatched: use ``jax.vmap`` or
        :mod:`jaxvs.studies` for batches).
      save_every: keep every k-th sample of the trajectory (0: none); k counts plant steps in
        the continuous loop and control ticks with a digital controller.
      key: a PRNG key for the image noise, needed when ``sensor.pixel_noise > 0``; the noise
        of step (continuous) or frame (digital) ``i`` is drawn from ``fold_in(key, i)``.
      checkpoint_every: when > 0 and no trajectory is saved, the scan is split into chunks of
        this many steps (ticks) that are rematerialised under reverse mode (memory ~
        ``n / c + c`` states instead of ``n``); when saving, chunks are the save intervals.
        Under reverse mode each step is rematerialised too; ``c >= n``: one chunk, every
        step's state stored (``n`` states), each step recomputed once, the fastest
        checkpointed gradient where it fits (:func:`loop_carry` gives the state's size).
      tile: under ``vmap`` on a CPU, a batch of more than ``tile`` runs runs in tiles of
        ``tile`` runs (a speed device, ``jaxvs._speed.tiles``: the results are bitwise the
        same for any tile size); default ``TILE`` (512) for the paper's arm, :data:`ARM_TILE`
        (128) for a planar arm.

    Works under ``jax.vmap`` over any array leaf, under ``jax.grad``/``jax.jvp``, and inside
    ``jax.jit``. Static fields are always checked; concrete array values are validated
    first (:class:`~jaxvs.ScenarioError`), traced ones give ``Status.INVALID_INPUT``.
    """
    if not isinstance(scenario, Scenario):
        raise ScenarioError(f"scenario must be a jaxvs.Scenario (e.g. jaxvs.paper_scenario()), "
                            f"got {type(scenario).__name__} {scenario!r:.80}")
    if not is_integer(save_every) or save_every < 0:
        raise ScenarioError(f"save_every must be an integer >= 0, got {save_every!r}")
    if not is_integer(checkpoint_every) or checkpoint_every < 0:
        raise ScenarioError(f"checkpoint_every must be an integer >= 0, got "
                            f"{checkpoint_every!r}")
    if tile is not None and (not is_integer(tile) or tile < 1):
        raise ScenarioError(f"tile must be an integer >= 1 (runs per tile), got {tile!r}")
    validate_static(scenario)  # (first: the default tile reads the arm)
    if tile is None:
        tile = TILE if scenario.plant.n_params == 7 else ARM_TILE
    save_every, checkpoint_every, tile = int(save_every), int(checkpoint_every), int(tile)
    # segments of the whole loop or longer are one segment: one program for them all
    checkpoint_every = min(checkpoint_every, _ticks(scenario))
    check_simulate_args(scenario, save_every, key)
    if is_concrete(scenario):
        check_unbatched(scenario)
        validate(scenario)
        ensure_room()
        if key is None and float(scenario.sensor.pixel_noise) > 0:
            raise ScenarioError("sensor.pixel_noise > 0 needs a key: simulate(sc, "
                                "key=jax.random.key(0)) (without one the run would be "
                                "noise-free)")
    if scenario.dtype == "float64" and not jax.config.jax_enable_x64:
        raise ScenarioError("dtype='float64' needs jax_enable_x64: call "
                            "jax.config.update('jax_enable_x64', True) first")
    return _batchable(save_every, checkpoint_every, tile)(_cast(scenario), key)


@functools.lru_cache(maxsize=None)
def _batchable(save_every: int, checkpoint_every: int, tile: int):
    """``_simulate`` for fixed static options, batched in tiles under ``vmap``
    (``jaxvs._speed.tiles``)."""
    return tiled(functools.partial(_simulate, save_every=save_every,
                                   checkpoint_every=checkpoint_every), tile)


TRACE_COUNT = [0]  # number of times the closed loop was traced (for recompilation checks)


def _continuous(sc, params, key, dtype, x0):
    """The paper's continuous loop: one RK4 step of :func:`rhs` per index ``i``."""
    integrate = Integrator(sc.integrator).step
    dt = sc.dt

    def noise_at(i):
        if key is None:
            return (0.0, 0.0)
        w = jax.random.normal(jax.random.fold_in(key, i), (2,), dtype) * params.pixel_noise
        return (w[0], w[1])

    def advance(x, i, acc, alive):
        t = i.astype(dtype) * dt
        noise = None if key is None else noise_at(i)
        P = plant_step(params, t)  # the true plant of the step that starts at t
        xn, out = integrate(lambda y, s: _rhs_stage(P, y, s, noise), x, t, dt)
        view = (in_view_terms(params.half_view[0], params.half_view[1], out.xi_meas)
                if params.hardware else True)
        # A measurement out of view ends the run at t (docs/model.md §11): the state at t
        # counts in the maxima and minima, the step that starts at t not in the integrals.
        acc = _accumulate(acc, out, t, dt, alive, sc, span=view)
        return xn, acc, out.det_rel, view, t

    def observe(x, i):
        t = i.astype(dtype) * dt
        return rhs(plant_step(params, t), x, t, noise_at(i))[1], t

    return dict(x0=x0, n=_ticks(sc), advance=advance, observe=observe, state=lambda x: x)


# The right-hand side traced once for the integrator's stages, which call it with arguments
# of the same types (a nested ``jit``: XLA inlines it, the program is the same). Its inputs'
# cotangents are kept finite (``jaxvs._speed.guard``: a failed run's step gives no NaN gradient).
# ``noise=None``: none (a pytree without leaves, so that no zero is traced as an argument).
_rhs_stage = jax.jit(lambda P, x, t, noise: rhs(*finite_cotangents((P, x)), t,
                                                (0.0, 0.0) if noise is None else noise))


def _digital(sc, params, key, dtype, x0):
    """A digital controller: one control tick (``substeps`` plant steps) per index ``k``."""
    integrate = Integrator(sc.integrator).step
    tc, dt, m = sc.control_period, sc.dt, sc.substeps

    def noise_of(j):
        if key is None:
            return (0.0, 0.0)
        w = jax.random.normal(jax.random.fold_in(key, j), (2,), dtype) * params.pixel_noise
        return (w[0], w[1])

    buf0 = initial_buffer(params, x0.q, sc.frame_buffer, noise_of(jnp.int32(0)))

    def advance(xb, k, acc, alive):
        x, buf = xb
        fold = lambda a, out, t, ok=True, span=True: _accumulate(  # noqa: E731
            a, out, t, dt, alive & ok, sc, span)
        xn, buf, acc, det_rel, view = tick(params, integrate, sc.control_update, tc, dt, m, x,
                                           buf, k, None if key is None else noise_of, fold,
                                           acc)
        t = k.astype(dtype) * tc
        return (xn, buf), acc, det_rel, view, t

    def observe(xb, k):
        x, buf = xb
        t = k.astype(dtype) * tc
        tr_tau = _tick_torque(params, x, buf, k, t)
        y = PlantState(x.q, x.dq)
        return observe_plant(params, y, x.xi_o, tr_tau, t), t

    return dict(x0=(x0, buf0), n=_ticks(sc), advance=advance, observe=observe,
                state=lambda xb: xb[0])


def _tick_torque(P, x, buf, k, t):
    """The applied torque of tick ``k`` at time ``t`` (for trajectory samples): one evaluation
    of the controller on the frame it would hold (no noise of a new capture)."""
    j_del = jnp.maximum(k - P.latency_ticks, 0) // P.frame_ticks
    frame = read_frame(buf, j_del % len(buf))
    tr = P.arm.trig(x.q)
    _, f_img = sense_obstacle(P, tr, P.arm.tip(tr))
    _, tau, _ = controller_rhs(P, tr, x.dq, x, frame, f_img, t)
    return saturate_terms(P.tau_max, tau) if P.hardware else tau


def _ticks(sc: Scenario) -> int:
    """The loop's number of iterations: plant steps, or control ticks of a digital loop."""
    return sc.n_steps if sc.control_period == 0 else sc.n_steps // sc.substeps


def loop_carry(scenario: Scenario) -> tuple[int, int]:
    """``(ticks, bytes)``: the closed loop's number of iterations (plant steps, or control
    ticks of a digital loop) and the bytes of the carry it keeps between two (the state and
    the metrics) for ``scenario`` (one run; a batch if every leaf has a leading run axis, as
    ``jaxvs.sim.batch.batch_scenarios`` gives). What a checkpointed reverse pass stores per step
    (``jaxvs._speed.remat.segment``). Traces only the loop's start, compiles nothing."""
    batched = np.ndim(scenario.q0) == 2
    runs = np.shape(scenario.q0)[0] if batched else 1
    # one run's shapes only (nothing is computed, also when ``scenario`` holds tracers)
    one = jax.tree_util.tree_map(
        lambda a: jax.ShapeDtypeStruct(np.shape(a)[1:] if batched else np.shape(a),
                                       jnp.result_type(a)), scenario)

    def start(sc):
        _, _, prog, acc0 = _start(_cast(sc), None)
        return prog["x0"], acc0

    shapes = jax.eval_shape(start, one)
    size = sum(s.size * s.dtype.itemsize for s in jax.tree_util.tree_leaves(shapes))
    return _ticks(one), int(size) * runs


def _start(sc: Scenario, key):
    """The loop's parameters, validity, program (``_continuous`` / ``_digital``) and initial
    metrics."""
    dtype = jnp.dtype(sc.dtype)
    params = derive(sc)
    inf = jnp.asarray(jnp.inf, dtype)
    # Array values cannot be checked under tracing: a run with an invalid value (or noise
    # without a key) starts failed with INVALID_INPUT instead of producing numbers.
    valid = traced_validity(sc) & ((sc.sensor.pixel_noise <= 0) if key is None else True)
    # The filter starts from the first measured image: noise of step / frame 0.
    noise0 = (0.0, 0.0)
    if key is not None:
        w = jax.random.normal(jax.random.fold_in(key, 0), (2,), dtype) * params.pixel_noise
        noise0 = (w[0], w[1])
    x_init = initial_state(params, sc, noise0)
    prog = (_continuous if sc.control_period == 0 else _digital)(sc, params, key, dtype, x_init)
    acc0 = dict(ise=jnp.zeros((), dtype), effort=jnp.zeros((), dtype),
                zone_penalty=jnp.zeros((), dtype), max_err2=jnp.full((), -1.0, dtype),
                min_clearance=inf, max_tau=jnp.zeros((), dtype),
                status=jnp.where(valid, 0, INVALID_INPUT).astype(jnp.int32),
                t_fail=jnp.where(valid, inf, 0.0).astype(dtype))
    return params, valid, prog, acc0


@functools.partial(jax.jit, static_argnums=(2, 3))
def _simulate(sc: Scenario, key, save_every: int, checkpoint_every: int) -> Rollout:
    TRACE_COUNT[0] += 1
    dtype = jnp.dtype(sc.dtype)
    params, valid, prog, acc0 = _start(sc, key)
    x0, n, advance, observe, state_of = (prog[k] for k in ("x0", "n", "advance", "observe",
                                                             "state"))

    def step(carry, i):
        x, acc = carry
        alive = acc["status"] == 0
        x_in = jax.tree_util.tree_map(lambda a, b: jnp.where(alive, a, b), x, x0)
        xn, acc, det_rel, in_view, t = advance(x_in, i, acc, alive)
        st = state_of(xn)
        code = (jnp.where(all_finite(st), 0, NONFINITE)
                | jnp.where(_max_abs(st.dq) > sc.max_joint_speed, OVERSPEED, 0)
                | jnp.where(jnp.abs(det_rel) < sc.min_det_rel, SINGULAR, 0)
                | jnp.where(in_view, 0, OUT_OF_VIEW))
        # the new state and its failure code once, not in each of the selects below
        xn, code = materialize_step((xn, code), t)
        ok = keep(alive & (code == 0))  # stored by ``remat``, not recomputed
        x = jax.tree_util.tree_map(lambda a, b: jnp.where(ok, a, b), xn, x)
        acc["status"] = jnp.where(alive, code, acc["status"]).astype(jnp.int32)
        acc["t_fail"] = jnp.where(alive & (code != 0), t, acc["t_fail"])
        return (x, acc), None

    def sample(x, out, alive, t):
        nan = jnp.asarray(jnp.nan, dtype)
        m = lambda v: jnp.where(alive, v, nan)  # noqa: E731
        vec = lambda c: jnp.stack([m(a) for a in c], -1)  # noqa: E731
        x = state_of(x)
        est = params.law.estimate_terms(x.controller)
        est = jnp.zeros((0,), dtype) if est is None else m(est)
        law = jax.tree_util.tree_map(m, params.law.state_view(x.controller))
        return dict(t=t, q=vec(x.q), dq=vec(x.dq), theta_hat=est, controller=law,
                    xi=vec(out.xi),
                    xi_err=vec(out.e), xi_o=vec(x.xi_o), ee=vec(out.ee),
                    target=vec(out.target), tau=vec(out.tau), clearance=m(out.clearance),
                    z=vec(x.z), dz=vec(x.dz), dxi_o=vec(x.dxi_o))

    body = step
    if checkpoint_every:
        # Under reverse mode a step keeps nothing but its carry (the state and the metrics)
        # and is recomputed in the backward pass: the forward pass then costs what it costs
        # without reverse mode, where a step that stored more of its values for the backward
        # pass made the forward pass slower (docs/performance.md, "Gradients": storing each
        # stage's input, 1.6x). ``remat`` stores one mask more (``jaxvs._speed.remat``).
        body = remat(step)

    def run(carry, i0, length):
        """``length`` steps from step index ``i0`` without outputs."""
        return lax.scan(body, carry, i0 + jnp.arange(length, dtype=jnp.int32))[0]

    def look(carry, i):
        """Outputs at the state of ``carry`` (index ``i``), whether it is alive, the time."""
        out, t = observe(carry[0], i)
        return out, carry[1]["status"] == 0, t

    # The initial carry per run under ``vmap`` and with (zero) tangents under ``jvp`` from the
    # start, as the loop's carry is after one step anyway: the transformations of ``scan``
    # then reach their fixed point without processing the step a second time (tracing).
    refs = [a for a in jax.tree_util.tree_leaves((sc, key))
            if jnp.issubdtype(jnp.result_type(a), jnp.number)
            or jax.dtypes.issubdtype(jnp.result_type(a), jax.dtypes.prng_key)]
    leaves, treedef = jax.tree_util.tree_flatten((x0, acc0))
    carry = jax.tree_util.tree_unflatten(treedef, spread(leaves, refs))
    chunk = save_every or checkpoint_every or n
    n_chunks, tail = divmod(n, chunk)

    def chunk_fn(carry, c):
        s = sample(carry[0], *look(carry, c * chunk)) if save_every else None
        return run(carry, c * chunk, chunk), s

    if checkpoint_every:
        chunk_fn = jax.checkpoint(chunk_fn)
    if n_chunks == 1 and not save_every:
        carry = run(carry, jnp.int32(0), chunk)
    else:
        carry, samples = lax.scan(chunk_fn, carry, jnp.arange(n_chunks, dtype=jnp.int32))
    if save_every:  # the sample at the last index closes the trajectory
        last = sample(carry[0], *look(carry, jnp.int32(n_chunks * chunk)))
        traj = jax.tree_util.tree_map(lambda a, b: jnp.concatenate([a, b[None]]), samples, last)
    if tail:  # (a scan of length 0 would still trace the step)
        carry = run(carry, jnp.int32(n_chunks * chunk), tail)
    out_end, alive_end, t_end = look(carry, jnp.int32(n))
    if not save_every:  # empty samples, shaped from the last observation
        shapes = jax.eval_shape(sample, carry[0], out_end, alive_end, t_end)
        traj = jax.tree_util.tree_map(lambda s: jnp.zeros((0, *s.shape), s.dtype), shapes)
    x, acc = carry
    x = state_of(x)
    acc = _accumulate(acc, out_end, t_end, 0.0, alive_end, sc)

    theta = jnp.stack(params.theta)
    theta_hat = params.law.estimate_terms(x.controller)
    m2 = acc.pop("max_err2")
    max_err = jnp.where(m2 >= 0, jnp.sqrt(jnp.maximum(m2, 0.0)), jnp.nan)
    param_error = (jnp.full((), jnp.nan, dtype) if theta_hat is None else
                   jnp.linalg.norm(theta_hat - theta) / jnp.linalg.norm(theta))
    metrics = Metrics(param_error=param_error, max_err=max_err, **acc)
    nan = jnp.asarray(jnp.nan, dtype)
    metrics = metrics.replace(**{k: jnp.where(valid, getattr(metrics, k), nan)
                                 for k in METRIC_NAMES if k not in ("status", "t_fail")})
    return Rollout(final=x.stacked(params.law), metrics=metrics, **traj)


def _accumulate(acc, out, t, dt, alive, sc, span=True):
    """Fold one observation (the state at time ``t``, weight ``dt``) into the metrics; none
    where not ``alive``, and where not ``span`` (bool; ``True``: everywhere) into the maxima
    and minima only (weight zero in the integrals: the state at the time a run ends)."""
    e2 = out.e[0] ** 2 + out.e[1] ** 2
    tau2 = functools.reduce(lambda a, b: a + b, [v ** 2 for v in out.tau])  # n joints
    intr = jnp.maximum(sc.obstacle.r - out.clearance, 0.0)
    w = jnp.where(alive if span is True else alive & span, dt, 0.0)
    acc = dict(acc)
    acc["ise"] = acc["ise"] + w * e2
    acc["effort"] = acc["effort"] + w * tau2
    acc["zone_penalty"] = acc["zone_penalty"] + w * intr * intr
    in_window = alive & (t >= sc.transient)
    acc["max_err2"] = jnp.where(in_window, jnp.maximum(acc["max_err2"], e2), acc["max_err2"])
    acc["min_clearance"] = jnp.where(alive, jnp.minimum(acc["min_clearance"], out.clearance),
                                     acc["min_clearance"])
    acc["max_tau"] = jnp.where(alive, jnp.maximum(acc["max_tau"], _max_abs(out.tau)),
                               acc["max_tau"])
    return acc


def _max_abs(v):
    """``max_i |v_i|`` of a tuple of arrays (joint rates or torques, n joints)."""
    return functools.reduce(jnp.maximum, [jnp.abs(a) for a in v])
