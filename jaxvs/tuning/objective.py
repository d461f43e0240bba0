"""The tuning objective: a weighted sum of a run's streaming metrics (docs/model.md §8), averaged
over
a batch of runs with the diverged runs masked, and its gradient through the closed loop.

.. math::

    J = w_{ise} \\int |e|^2 dt + w_{effort} \\int |\\tau|^2 dt
        + w_{zone} \\int \\max(0, r - |d|)^2 dt + \\sum_k w_k m_k(\\text{rollout})

with ``e`` the image error of eq. (11) (px), ``tau`` the torque of eq. (15) (N m) and ``d`` the
obstacle distance of eq. (1) (m). The zone term is the smooth (C¹) penalty for entering the
obstacle's ``r``-zone; the ``m_k`` are optional user metrics of the :class:`~jaxvs.Rollout`.
Default weights (:class:`Objective`) make each term of order 1 on the paper scenario over a
5–6 s horizon that includes the first obstacle encounter (the figures behind them are in
:class:`Objective`'s docstring).

The batch objective over runs ``i = 1..n`` (the nominal scenario, or Monte Carlo plants for
robust tuning) with ``V`` the runs that neither diverged nor gave a non-finite ``J_i``:

.. math::

    J_{batch} = \\frac{1}{|V|} \\sum_{i \\in V} J_i + P \\frac{n - |V|}{n}

``P`` (``Objective.diverged_loss``) charges each diverged run without giving it a gradient, so
the gradient is exactly that of the batch without the masked runs. (A diverged run stops
accumulating its metrics, so its raw ``J_i`` would look *good*: it must not be averaged in.)
Masking in one pass: the simulation that gives the value also gives the mask ``V``
(held fixed, stop-gradient, for the derivative) and a masked run's value is replaced by 0,
so its cotangent is zero (``jnp.where``'s derivative is a select, which drops the other
branch exactly). A diverged run's state is frozen at its last good state and the closed
loop's reverse-mode guard (``jaxvs._speed.guard``) turns the ``0 * inf`` of its zero
cotangent meeting an overflowed partial derivative into 0, so neither a NaN value nor a NaN
cotangent/tangent reaches the parameters (``tests/test_tuning.py``, ``tests/test_rollout.py``).
(An earlier form ran a forward pre-pass to find ``V`` first: one more simulation of the
batch per gradient.)

Reverse vs forward mode
-----------------------
``mode="reverse"`` (``jax.value_and_grad``): cost a few forward simulations whatever the
number ``p`` of tuned scalars; memory bounded by ``Objective.checkpoint_every = c``, which
makes :func:`jaxvs.simulate` rematerialise chunks of ``c`` steps, so the stored state is
~``batch × (n_steps / c + c)`` steps instead of ``batch × n_steps`` (``c`` near
``sqrt(n_steps)``). The default, ``None``, stores every step's state (one chunk: each step
recomputed once, no chunk recomputed, the fastest checkpointed gradient) where the batch's
states of all steps take at most 256 MiB (``jaxvs._speed.remat.segment``; the paper's loop
in float32 keeps 108 bytes per run and step: batch 64 over 20 s is 132 MiB), and chunks of
250 steps beyond. ``mode="forward"`` (``jax.jacfwd``): ``p`` tangents travel with the
forward pass; nothing is stored along time (memory flat in the horizon, no checkpointing
needed), cost ~``1 + p`` forward passes, but the tangents fill otherwise idle SIMD lanes.
``mode="auto"`` picks forward when ``batch × p <= AUTO_FORWARD_MAX`` (192), inside the
crossover band measured on CPU (forward mode faster up to 160–256, reverse from about 400:
``python benchmarks/crossover.py``, docs/guides/tuning.md).

Trajectory metrics: a user metric that needs the trajectory (``rollout.q``, …) needs
``Objective.save_every = k > 0``; then the saved samples (``n_steps / k`` of every trajectory
field per run) are kept for the backward pass, and the remat chunks are the save intervals
(memory ~ ``batch × (n_steps / k × 24 + k × state)``). Metrics on ``rollout.metrics`` or
``rollout.final`` need no trajectory. ``Objective`` is a static (hashed) argument of the
compiled programs: define ``fn`` once, not as a fresh lambda per call, to avoid recompiling.
"""

from __future__ import annotations

import dataclasses
import functools
import warnings

import jax
import jax.numpy as jnp
import numpy as np
from jax.flatten_util import ravel_pytree

from typing import Mapping

from ..sim.batch import batch_scenarios, batch_size
from .._checks import is_finite_number, is_integer
from .._memory import ensure_room
from ..model.controller import Gains
from ..errors import ScenarioError, StudyError, TuningError
from .._speed import compiler_options, segment
from ..sim.rollout import loop_carry, simulate
from ..sim.scenario import validate
from ..studies.axes import with_gains
from .parametrization import GainParametrization

MODES = ("reverse", "forward", "auto")
AUTO_FORWARD_MAX = 192  # mode="auto": forward mode while batch × tuned scalars <= this


@dataclasses.dataclass(frozen=True)
class Objective:
    """Weights and horizon of the tuning objective (see the module docstring).

    ``w_ise`` 1/(px² s), ``w_effort`` 1/(N² m² s), ``w_zone`` 1/(m² s): weights of
    ``metrics.ise``, ``metrics.effort``, ``metrics.zone_penalty``. ``extra``: pairs
    ``(weight, fn)`` with ``fn(rollout) -> scalar`` for one run (needs ``save_every > 0`` if it
    reads the trajectory). ``horizon`` (s): simulated duration (default: the scenario's; must
    be a whole number of steps). ``diverged_loss``: ``P``, the charge per diverged run.
    ``checkpoint_every``: remat chunk in steps (control ticks in a digital loop) for reverse
    mode (0: none; ``None``, the default: every step's state stored where it fits, else
    chunks of 250; memory note in the module docstring). ``save_every``: trajectory
    decimation passed to :func:`jaxvs.simulate`.
    ``noise_seed``: pixel noise for a batch with ``sensor.pixel_noise > 0`` (a real camera,
    :func:`jaxvs.realistic_scenario`): run ``i`` of the batch draws its noise from
    ``fold_in(PRNGKey(noise_seed), i)``, the same at every evaluation (a fixed sample, so the
    objective stays a deterministic function of the gains); ``None``: the batch must be
    noise-free (a noisy batch is refused rather than run without noise).

    Default weights: on the paper scenario over 5–6 s, ``ise`` is of order 1e3 px² s (mostly
    the start-up transient), ``effort`` 1e3 N² m² s and a brief intrusion of a few mm into the
    r-zone gives ``zone_penalty`` of order 1e-5 m² s; hence ``w_ise = w_effort = 1e-3`` and
    ``w_zone = 1e5``.
    """

    w_ise: float = 1e-3
    w_effort: float = 1e-3
    w_zone: float = 1e5
    extra: tuple = ()
    horizon: float | None = None
    diverged_loss: float = 100.0
    checkpoint_every: int | None = None
    save_every: int = 0
    noise_seed: int | None = None

    def check(self):
        for name in ("w_ise", "w_effort", "w_zone", "diverged_loss"):
            v = getattr(self, name)
            if not (is_finite_number(v) and v >= 0):
                raise TuningError(f"Objective.{name} must be a finite number >= 0, got {v!r}")
        if self.horizon is not None and not (is_finite_number(self.horizon)
                                             and self.horizon > 0):
            raise TuningError(f"Objective.horizon must be a positive number of seconds, "
                              f"got {self.horizon!r}")
        v = self.checkpoint_every
        if v is not None and (not is_integer(v) or v < 0):
            raise TuningError(f"Objective.checkpoint_every must be an integer >= 0 or None, "
                              f"got {v!r}")
        if not is_integer(self.save_every) or self.save_every < 0:
            raise TuningError(f"Objective.save_every must be an integer >= 0, got "
                              f"{self.save_every!r}")
        ns = self.noise_seed
        if ns is not None and (not is_integer(ns) or ns < 0):
            raise TuningError(f"Objective.noise_seed must be None or an integer >= 0, got {ns!r}")
        for k, item in enumerate(self.extra):
            if not (isinstance(item, tuple) and len(item) == 2 and callable(item[1])
                    and is_finite_number(item[0])):
                raise TuningError(f"Objective.extra[{k}] must be a pair (weight, fn(rollout)),"
                                  f" got {item!r}")
        return self

    def metric_terms(self, ise, effort, zone_penalty):
        """``{"ise", "effort", "zone": weighted value}`` from the metrics (arrays or scalars,
        NumPy or JAX)."""
        return {"ise": self.w_ise * ise, "effort": self.w_effort * effort,
                "zone": self.w_zone * zone_penalty}

    def terms(self, rollout):
        """``{term: weighted value}`` for one run (scalars)."""
        m = rollout.metrics
        out = self.metric_terms(m.ise, m.effort, m.zone_penalty)
        for k, (w, fn) in enumerate(self.extra):
            out[f"extra{k}"] = w * jnp.asarray(fn(rollout), m.ise.dtype)
        return out

    def run_loss(self, rollout):
        """``J`` of one run (scalar)."""
        return sum(self.terms(rollout).values())


def tuning_batch(scenarios, horizon=None):
    """:func:`jaxvs.sim.batch.batch_scenarios`, its errors as :class:`TuningError`."""
    try:
        return batch_scenarios(scenarios, horizon)
    except ScenarioError as exc:
        raise TuningError(f"invalid scenario for tuning: {exc}") from exc


def is_groups(scenarios) -> bool:
    """Whether ``scenarios`` is a sequence of *batched* scenarios (groups of runs, each with
    its own static fields, e.g. one batch per update form of the digital controller), rather
    than one scenario, one batch or a sequence of unbatched scenarios (one batch)."""
    from ..sim.scenario import Scenario

    if isinstance(scenarios, Scenario) or not isinstance(scenarios, (list, tuple)):
        return False
    batched = [isinstance(s, Scenario) and np.ndim(s.q0) == 2 for s in scenarios]
    if any(batched) and not all(batched):
        raise TuningError("scenarios mixes batched and unbatched scenarios: give one batch, a "
                          "sequence of unbatched scenarios (one batch) or a sequence of "
                          "batched scenarios (groups, each compiled once)")
    return bool(scenarios) and all(batched)


def tuning_groups(scenarios, horizon=None) -> list:
    """The batches of ``scenarios`` (:func:`tuning_batch` of each group when
    :func:`is_groups`, else one batch), validated."""
    if is_groups(scenarios):
        return [tuning_batch(s, horizon) for s in scenarios]
    return [tuning_batch(scenarios, horizon)]


def _concat_info(infos):
    """One ``info`` of several groups: per-run ``J``, ``valid`` and ``metrics`` joined along
    the run axis (groups in order), ``n_masked`` summed."""
    if len(infos) == 1:
        return infos[0]
    return {"J": jnp.concatenate([i["J"] for i in infos]),
            "valid": jnp.concatenate([i["valid"] for i in infos]),
            "n_masked": sum(i["n_masked"] for i in infos),
            "metrics": jax.tree_util.tree_map(lambda *a: jnp.concatenate(a),
                                              *[i["metrics"] for i in infos])}


def _check_noise(objective, batch):
    """A batch with pixel noise needs ``Objective.noise_seed`` (without a key a noisy run
    would start failed with INVALID_INPUT and be masked)."""
    if objective.noise_seed is None and np.any(np.asarray(batch.sensor.pixel_noise) > 0):
        raise TuningError("the batch has sensor.pixel_noise > 0: give Objective(noise_seed=...) "
                          "for its noise, or set the noise to 0")
    return batch


def _noise_keys(objective, batch):
    """Per-run PRNG keys ``fold_in(PRNGKey(noise_seed), i)`` (None without a noise seed)."""
    if objective.noise_seed is None:
        return None
    base = jax.random.PRNGKey(objective.noise_seed)
    return jax.vmap(lambda i: jax.random.fold_in(base, i))(jnp.arange(batch_size(batch)))


def _run_losses(parametrization: GainParametrization, objective: Objective, params, batch,
                valid=None):
    """Per-run ``J_i`` (n,) and metrics for tuned ``params``; where ``valid`` (n,) bool is
    given, masked runs use their own stop-gradient scenario gains (first ``where``)."""

    ckpt = objective.checkpoint_every
    if ckpt is None:  # every step's state stored where it fits (jaxvs._speed.remat.segment)
        ckpt = segment(*loop_carry(batch))

    def one(sc, ok, key):
        tuned = parametrization.apply(params, sc)
        if ok is not None:
            tuned = parametrization.masked(tuned, sc, ok)
        r = simulate(tuned, save_every=objective.save_every, checkpoint_every=ckpt, key=key)
        return objective.run_loss(r), r.metrics

    keys = _noise_keys(objective, batch)
    k_axis = None if keys is None else 0
    if valid is None:
        return jax.vmap(lambda sc, k: one(sc, None, k), in_axes=(0, k_axis))(batch, keys)
    return jax.vmap(one, in_axes=(0, 0, k_axis))(batch, valid, keys)


def batch_loss(objective, J, valid, xp=jnp):
    """The batch objective from per-run ``J`` and ``valid`` along the last axis (second
    ``where``); ``xp``: ``jax.numpy`` (traced) or ``numpy``."""
    n = J.shape[-1]
    n_valid = xp.sum(valid, -1)
    total = xp.sum(xp.where(valid, J, 0.0), -1)
    return total / xp.maximum(n_valid, 1) + objective.diverged_loss * (n - n_valid) / n


def _validity(J, metrics):
    return (metrics.status == 0) & jnp.isfinite(J)


def _value_impl(parametrization, objective, params, batch):
    J, metrics = _run_losses(parametrization, objective, params, batch)
    valid = _validity(J, metrics)
    info = {"J": J, "valid": valid, "n_masked": jnp.sum(~valid), "metrics": metrics}
    return batch_loss(objective, J, valid), info


def _grad_impl(parametrization, objective, mode, params, batch):
    """``(J_batch, gradient, info)`` in one pass: the mask ``valid`` (n,) is found in the
    same simulation and held fixed (stop-gradient) for the derivative. A masked run's value
    is replaced by 0 (the second ``where``), so its cotangent is zero; the closed loop's
    reverse-mode guard (``jaxvs._speed.guard``) keeps the zero cotangent of a failed run
    from meeting an infinite partial derivative, and forward mode selects its tangents away
    with its frozen state: neither mode lets a diverged run's NaN reach the parameters
    (``tests/test_tuning.py``)."""

    def loss(p):
        J, metrics = _run_losses(parametrization, objective, p, batch)
        valid = jax.lax.stop_gradient(_validity(J, metrics))
        info = {"J": J, "valid": valid, "n_masked": jnp.sum(~valid), "metrics": metrics}
        return batch_loss(objective, J, valid), info

    if mode == "reverse":
        (val, info), g = jax.value_and_grad(loss, has_aux=True)(params)
        return val, g, info
    flat, unravel = ravel_pytree(params)

    def both(f):
        v, info = loss(unravel(f))
        return v, (v, info)

    g, (val, info) = jax.jacfwd(both, has_aux=True)(flat)
    return val, unravel(g), info


# Module-level jits with the parametrisation, objective and mode static: every BatchObjective
# (and tune, evaluate) with equal settings and batch shape shares one compiled program.
@functools.lru_cache(maxsize=None)
def _jits():
    """The two jits, made on first use (their compiler options depend on the backend)."""
    opts = compiler_options()
    return (jax.jit(_value_impl, static_argnums=(0, 1), compiler_options=opts),
            jax.jit(_grad_impl, static_argnums=(0, 1, 2), compiler_options=opts))


def _value_jit(*args):
    ensure_room()
    return _jits()[0](*args)


def _grad_jit(*args):
    ensure_room()
    return _jits()[1](*args)


def _value_and_grad(parametrization, objective, mode, params, batch):
    # One compiled program: the value, the mask of the diverged runs and the gradient with
    # that mask held fixed (a forward pre-pass would cost one more simulation of the batch).
    return _grad_jit(parametrization, objective, mode, params, batch)


class BatchObjective:
    """The differentiable batch objective ``J_batch(params)`` for fixed scenarios.

    ``value(params)`` returns ``(J_batch, info)``, ``value_and_grad(params)`` returns
    ``(J_batch, grad, info)`` (``grad`` the same pytree as ``params``); ``info`` holds the
    per-run ``J`` (n,), ``valid`` (n,) bool, ``n_masked`` and the per-run ``metrics``
    (:class:`~jaxvs.Metrics` with (n,) leaves). Both are jitted with the settings static, so
    nothing recompiles when only parameter values change.

    Groups: ``scenarios`` may be a sequence of ``G`` batched scenarios with different static
    fields (:func:`is_groups`; e.g. the same plants under each update form of the digital
    controller, docs/model.md §11). Each group is its own compiled program (compiled once)
    and the objective is the mean of the groups' batch objectives,
    ``J = (1/G) sum_g J_batch,g``, so its gradient is ``(1/G) sum_g grad J_batch,g`` (each
    group's masked runs contribute none); ``info`` joins the groups' runs in order
    (``n`` = every group's runs).
    """

    def __init__(self, parametrization: GainParametrization, scenarios,
                 objective: Objective | None = None, *, mode: str = "reverse"):
        self.objective = (objective or Objective()).check()
        if mode not in MODES:
            raise TuningError(f"mode must be one of {MODES}, got {mode!r}")
        self.parametrization = parametrization
        self.groups = [_check_noise(self.objective, b)
                       for b in tuning_groups(scenarios, self.objective.horizon)]
        self.batch = self.groups[0]
        self.n = sum(batch_size(b) for b in self.groups)
        if mode == "auto":
            largest = max(batch_size(b) for b in self.groups)
            mode = "forward" if largest * parametrization.size <= AUTO_FORWARD_MAX else "reverse"
        self.mode = mode

    def value(self, params):
        """``(J_batch, info)`` at ``params`` (forward only)."""
        out = [_value_jit(self.parametrization, self.objective, params, b) for b in self.groups]
        if len(out) == 1:
            return out[0]
        return sum(v for v, _ in out) / len(out), _concat_info([i for _, i in out])

    def value_and_grad(self, params):
        """``(J_batch, grad, info)``; masked runs contribute no gradient."""
        out = [_value_and_grad(self.parametrization, self.objective, self.mode, params, b)
               for b in self.groups]
        if len(out) == 1:
            return out[0]
        k = len(out)
        grad = jax.tree_util.tree_map(lambda *g: sum(g) / k, *[g for _, g, _ in out])
        return sum(v for v, _, _ in out) / k, grad, _concat_info([i for _, _, i in out])


def evaluate(gains_or_params, scenarios, objective: Objective | None = None,
             parametrization: GainParametrization | None = None, *, pmap=None):
    """Forward evaluation of the batch objective for given gains.

    ``gains_or_params``: with ``parametrization``, its unconstrained parameters
    (``{name: u}``, as :func:`~jaxvs.tuning.tune` holds them); without, a gain set
    ``{name: value}`` put into every run (:func:`jaxvs.studies.axes.with_gains`: names as
    for a grid axis, ``"K"``, ``"b0"``, ``"controller.Kd"``; each value the leaf's whole value
    or its diagonal; e.g. :meth:`~jaxvs.tuning.TuneResult.tuned_gains`), checked (invalid
    gains are refused). A :class:`~jaxvs.Gains` is the gain set of the filters' gains.
    Returns a dict with ``objective`` (J_batch), ``n_diverged``, the mean weighted ``terms``
    over valid runs and the mean raw metrics over valid runs. ``scenarios`` as for
    :class:`BatchObjective`, groups included (then ``objective`` is the mean of the groups'
    and ``groups`` lists each group's). ``pmap``: deprecated name of ``parametrization``.
    """
    parametrization = _renamed(parametrization, pmap, "evaluate")
    objective = (objective or Objective()).check()
    groups = [_check_noise(objective, b) for b in tuning_groups(scenarios, objective.horizon)]
    if parametrization is None:
        gains = gains_or_params
        if isinstance(gains, Gains):
            gains = {f"gains.{k}": v for k, v in dataclasses.asdict(gains).items()}
        if not isinstance(gains, Mapping):
            raise TuningError(f"evaluate: give a gain set {{name: value}}, or parameters with "
                              f"their parametrization, got {type(gains).__name__}")
        try:  # invalid gains are refused, not reported as diverged runs
            groups = [with_gains(b, gains, None) for b in groups]
            for b in groups:
                validate(b)
        except (ScenarioError, StudyError) as exc:
            raise TuningError(f"evaluate: invalid gains: {exc}") from exc
        parametrization = GainParametrization((), {})
        params = {}
    else:
        params = gains_or_params
    out = [_value_jit(parametrization, objective, params, b) for b in groups]
    val = out[0][0] if len(out) == 1 else sum(v for v, _ in out) / len(out)
    res = _summarise(objective, val, _concat_info([i for _, i in out]))
    if len(out) > 1:  # groups: the objective is the mean of the groups' batch objectives
        res["groups"] = [float(v) for v, _ in out]
    return res


def _renamed(parametrization, pmap, where):
    """The ``parametrization`` argument, or the value of its deprecated name ``pmap``."""
    if pmap is None:
        return parametrization
    if parametrization is not None:
        raise TuningError(f"{where}: give parametrization, not both it and pmap")
    warnings.warn(f"{where}(pmap=...) is deprecated; use parametrization=...",
                  DeprecationWarning, stacklevel=3)
    return pmap


def _summarise(objective, val, info):
    valid = np.asarray(info["valid"])
    m = jax.tree_util.tree_map(np.asarray, info["metrics"])
    mean = lambda a: float(np.mean(a[valid])) if valid.any() else float("nan")  # noqa: E731
    metrics = {k: mean(getattr(m, k)) for k in ("ise", "effort", "zone_penalty", "max_err",
                                                 "min_clearance", "max_tau")}
    terms = objective.metric_terms(metrics["ise"], metrics["effort"], metrics["zone_penalty"])
    return {"objective": float(val), "n_runs": int(valid.size),
            "n_diverged": int((~valid).sum()), "terms": terms, "metrics": metrics,
            "J_runs": np.asarray(info["J"], np.float64).tolist()}
