"""Gradient-based tuning of the controller gains through the whole closed loop.

The objective of one run is a weighted sum of the streaming metrics of :func:`jaxvs.simulate`
(SPEC §8) and of any metric a user adds as a function of the :class:`~jaxvs.Rollout`:

.. math::

    J = w_{ise} \\int |e|^2 dt + w_{effort} \\int |\\tau|^2 dt
        + w_{zone} \\int \\max(0, r - |d|)^2 dt + \\sum_k w_k m_k(\\text{rollout})

with ``e`` the image error of eq. (11) (px), ``tau`` the torque of eq. (15) (N m) and ``d`` the
obstacle distance of eq. (1) (m). The zone term is the smooth (C¹) penalty for entering the
obstacle's ``r``-zone. Default weights (:class:`Objective`) make each term of order 1 on the
paper scenario over a 5–6 s horizon that includes the first obstacle encounter (r-zone entry
at ~4.4 s, exit at ~5.4 s): ``ise`` ≈ 700 px² s (mostly the initial 108 px transient),
``effort`` ≈ 1500–2800 N² m² s and an intrusion of 6 mm for ~1 s (``zone_penalty`` ≈ 1e-5
m² s), hence ``w_ise = w_effort = 1e-3`` and ``w_zone = 1e5``.

The batch objective over runs ``i = 1..n`` (the nominal scenario, or Monte Carlo plants for
robust tuning) with ``V`` the runs that neither diverged nor gave a non-finite ``J_i``:

.. math::

    J_{batch} = \\frac{1}{|V|} \\sum_{i \\in V} J_i + P \\frac{n - |V|}{n}

``P`` (``Objective.diverged_loss``) charges each diverged run without giving it a gradient, so
the gradient is exactly that of the batch without the masked runs. (A diverged run stops
accumulating its metrics, so its raw ``J_i`` would look *good*: it must not be averaged in.) Masking uses the
double-``where`` trick: a forward pre-pass finds ``V``; in the differentiated pass a masked
run is fed its own (stop-gradient) scenario gains instead of the tuned ones, and its value is
replaced by 0 afterwards, so neither a NaN value nor a NaN cotangent/tangent reaches the
parameters (``jnp.where``'s derivative is a select, which drops the other branch exactly).
The pre-pass costs one extra forward simulation of the batch per gradient (~10 % of a
reverse-mode gradient).

Tunable gains (:data:`TUNABLE`): the diagonals of ``Lambda``, ``K`` (2), ``Gamma``, ``L`` (7)
and the impedance diagonals ``Mm``, ``Bb``, ``Kk`` (2); off-diagonal entries stay as in the
scenario. Each is switched on by naming it, kept positive by a ``log`` (default) or
``softplus`` map with optional positive bounds, and may be ``shared`` (one scalar for the whole
diagonal). See :class:`GainSpec`.

Reverse vs forward mode
-----------------------
``mode="reverse"`` (``jax.value_and_grad``): cost about 3–6 forward simulations whatever the
number ``p`` of tuned scalars; memory bounded by ``Objective.checkpoint_every = c``, which
makes :func:`jaxvs.simulate` rematerialise chunks of ``c`` steps, so the stored state is
~``batch × (n_steps / c + c)`` steps instead of ``batch × n_steps`` (``c`` near
``sqrt(n_steps)``). ``mode="forward"`` (``jax.jacfwd``): ``p`` tangents travel with the
forward pass; nothing is stored along time (memory flat in the horizon, no checkpointing
needed), cost ~``1 + p`` forward passes, but the tangents fill otherwise idle SIMD lanes.
``mode="auto"`` picks forward when ``batch × p <= AUTO_FORWARD_MAX`` (192).

Measured on this project's 2-core CPU (shared), float32 RK4, 2 s horizon, one gradient incl.
the masking pre-pass: batch 8: reverse 0.39 s (p = 6) / 0.57 s (p = 24), forward 0.23 s
(p = 1), 0.26 s (p = 6), 0.52 s (p = 24); batch 64: reverse 0.61 s (p = 6) / 1.18 s (p = 24),
forward 0.80 s (p = 6) / 2.19 s (p = 24). Forward mode also compiled faster (15–21 s vs
20–32 s) and peaked lower (0.8 vs 1.2 GB RSS). Rule of thumb: forward mode is cheaper while
``batch × p`` stays below ~200 run-tangents (few tuned scalars, small batches, or when memory
is the constraint over very long horizons); reverse mode wins for many scalars on large
batches, since its cost does not grow with ``p``.

Memory, measured (peak RSS of the whole process, float32, 6 tuned scalars, batch 64):
reverse mode with ``checkpoint_every=250`` needs 1.18 GB for a 2 s and 1.16 GB for a 20 s
horizon (20 000 steps, one gradient 8.3 s); without checkpointing it grows by ~100 MB per
simulated second (1.25 GB at 2 s, 1.45 GB at 4 s; ~3.1 GB extrapolated to 20 s).

Trajectory metrics: a user metric that needs the trajectory (``rollout.q``, …) needs
``Objective.save_every = k > 0``; then the saved samples (``n_steps / k`` of 11 fields per
run) are kept for the backward pass, and the remat chunks are the save intervals (memory ~
``batch × (n_steps / k × 24 + k × state)``). Metrics on ``rollout.metrics`` or
``rollout.final`` need no trajectory. ``Objective`` is a static (hashed) argument of the
compiled programs: define ``fn`` once, not as a fresh lambda per call, to avoid recompiling.
"""

from __future__ import annotations

import dataclasses
import math
import time
from typing import Callable, Mapping, Sequence

import jax
import jax.numpy as jnp
import numpy as np
import optax
from jax.flatten_util import ravel_pytree

from .controller import Gains
from .errors import TuningError
from .rollout import simulate
from .scenario import Scenario, ScenarioError, validate

# name -> (kind, size): "matrix" gains are tuned on their diagonal, "vector" gains entirely.
TUNABLE = {"Lambda": ("matrix", 2), "K": ("matrix", 2), "Gamma": ("matrix", 7),
           "L": ("matrix", 7), "Mm": ("vector", 2), "Bb": ("vector", 2), "Kk": ("vector", 2)}
TRANSFORMS = ("log", "softplus")
MODES = ("reverse", "forward", "auto")
AUTO_FORWARD_MAX = 192  # mode="auto": forward mode while batch × tuned scalars <= this


# --- parametrisation ----------------------------------------------------------------------

@dataclasses.dataclass(frozen=True)
class GainSpec:
    """How one gain is tuned.

    ``name``: one of :data:`TUNABLE`. ``transform``: ``"log"`` (value = exp(u); natural for
    gains spanning decades) or ``"softplus"`` (value = softplus(u)). ``lower``/``upper``:
    optional positive bounds in the gain's units (``lower < upper``); the map then squeezes
    ``u`` smoothly into them (slope 1 away from a one-sided bound, or at the centre of a
    two-sided one, in log space for ``"log"``). ``shared``: one scalar for the whole diagonal
    (the scenario's diagonal must then be uniform).
    """

    name: str
    transform: str = "log"
    lower: float | None = None
    upper: float | None = None
    shared: bool = False

    def check(self):
        if self.name not in TUNABLE:
            raise TuningError(f"unknown gain name {self.name!r}; tunable gains are "
                              f"{', '.join(TUNABLE)}")
        if self.transform not in TRANSFORMS:
            raise TuningError(f"{self.name}.transform must be one of {TRANSFORMS}, "
                              f"got {self.transform!r}")
        for side in ("lower", "upper"):
            b = getattr(self, side)
            if b is not None and not (isinstance(b, (int, float)) and math.isfinite(b) and b > 0):
                raise TuningError(f"{self.name}.{side} bound must be a finite number > 0, "
                                  f"got {b!r}")
        if self.lower is not None and self.upper is not None and not self.lower < self.upper:
            raise TuningError(f"{self.name} bounds must satisfy lower < upper, got "
                              f"lower={self.lower}, upper={self.upper}")
        return self

    def _interval(self):
        """The interval of the transformed variable ``w`` (log of the value for ``"log"``)."""
        if self.transform == "log":
            lo = -math.inf if self.lower is None else math.log(self.lower)
            hi = math.inf if self.upper is None else math.log(self.upper)
        else:
            lo = 0.0 if self.lower is None else float(self.lower)
            hi = math.inf if self.upper is None else float(self.upper)
        return lo, hi

    def forward(self, u):
        """Unconstrained ``u`` -> gain value (strictly inside the bounds)."""
        a, b = self._interval()
        w = _squash(u, a, b)
        return jnp.exp(w) if self.transform == "log" else w

    def inverse(self, v):
        """Gain value (NumPy) -> unconstrained ``u``; raises if ``v`` is not inside the bounds."""
        v = np.asarray(v, np.float64)
        lo = 0.0 if self.lower is None else self.lower
        hi = math.inf if self.upper is None else self.upper
        if np.any(v <= lo) or np.any(v >= hi):
            raise TuningError(f"{self.name} = {v.tolist()} must lie strictly inside its "
                              f"bounds ({lo}, {hi})")
        a, b = self._interval()
        return _unsquash(np.log(v) if self.transform == "log" else v, a, b)


def _squash(u, a, b):
    """Smooth bijection R -> (a, b) (``a``/``b`` may be infinite), slope 1 where possible."""
    if math.isinf(a) and math.isinf(b):
        return u
    if math.isinf(b):
        return a + jax.nn.softplus(u - a)
    if math.isinf(a):
        return b - jax.nn.softplus(b - u)
    m, s = 0.5 * (a + b), 0.25 * (b - a)
    return a + (b - a) * jax.nn.sigmoid((u - m) / s)


def _softplus_inv(y):
    return y + np.log(-np.expm1(-y))


def _unsquash(w, a, b):
    """Inverse of :func:`_squash` (NumPy)."""
    if math.isinf(a) and math.isinf(b):
        return w
    if math.isinf(b):
        return a + _softplus_inv(w - a)
    if math.isinf(a):
        return b - _softplus_inv(b - w)
    m, s = 0.5 * (a + b), 0.25 * (b - a)
    p = (w - a) / (b - a)
    return m + s * np.log(p / (1.0 - p))


def _diag(gains, name):
    g = np.asarray(getattr(gains, name), np.float64)
    return np.diagonal(g, axis1=-2, axis2=-1) if TUNABLE[name][0] == "matrix" else g


@dataclasses.dataclass(frozen=True)
class GainParametrization:
    """Maps unconstrained parameters ``{name: u (k,)}`` (``k`` = 1 if shared, else the
    diagonal size) to :class:`~jaxvs.Gains` and back. ``init`` holds the parameters of the
    starting gains (those of the scenario(s) the parametrisation was built from)."""

    specs: tuple
    init: dict = dataclasses.field(compare=False)  # hash/eq by specs: a static jit argument

    @property
    def names(self):
        return tuple(s.name for s in self.specs)

    @property
    def size(self):
        """Number of tuned scalars."""
        return int(sum(np.size(u) for u in self.init.values()))

    def values(self, params):
        """``{name: diagonal values (n,)}`` of the tuned gains (shared ones broadcast)."""
        out = {}
        for s in self.specs:
            v = s.forward(params[s.name])
            out[s.name] = jnp.broadcast_to(v, (TUNABLE[s.name][1],))
        return out

    def apply(self, params, gains: Gains) -> Gains:
        """``gains`` (unbatched) with the tuned diagonals replaced; other entries kept."""
        changes = {}
        for name, v in self.values(params).items():
            g = jnp.asarray(getattr(gains, name))
            v = v.astype(g.dtype)
            if TUNABLE[name][0] == "matrix":
                g = g - jnp.diag(jnp.diag(g)) + jnp.diag(v)
            else:
                g = v
            changes[name] = g
        return gains.replace(**changes)

    def params_from_values(self, values: Mapping[str, object], dtype=np.float64):
        """Unconstrained parameters for ``{name: value (scalar or (n,))}`` (NumPy)."""
        out = {}
        for s in self.specs:
            v = np.asarray(values[s.name], np.float64)
            v = v.reshape(-1)[:1] if s.shared else np.broadcast_to(v, (TUNABLE[s.name][1],))
            out[s.name] = jnp.asarray(s.inverse(v), dtype)
        return out

    def gains_dict(self, params):
        """JSON-able ``{name: [diagonal values]}`` of ``params``."""
        return {k: np.asarray(v, np.float64).tolist() for k, v in self.values(params).items()}


def parametrize(tune, base: Gains | Scenario | None = None, *, transform: str = "log",
                bounds: Mapping[str, tuple] | None = None, shared: bool = False,
                dtype=np.float32) -> GainParametrization:
    """Build the parametrisation of the gains to tune.

    ``tune``: ``"Lambda,K"``, a sequence of names and/or :class:`GainSpec`, or a mapping
    ``{name: GainSpec kwargs}``. ``base``: the starting gains (a :class:`~jaxvs.Gains`, or a
    scenario, possibly batched, whose first run's gains are used; default the paper's).
    ``transform``, ``bounds`` (``{name: (lower, upper)}``, either may be None) and ``shared``
    apply to the names given as strings. Raises :class:`TuningError` naming the field.
    """
    if isinstance(tune, str):
        tune = [t.strip() for t in tune.split(",") if t.strip()]
    if isinstance(tune, Mapping):
        tune = [GainSpec(name=k, **dict(v or {})) for k, v in tune.items()]
    bounds = dict(bounds or {})
    specs = []
    for t in tune:
        if isinstance(t, GainSpec):
            spec = t
        elif isinstance(t, str):
            lo, hi = bounds.pop(t, (None, None)) if t in bounds else (None, None)
            spec = GainSpec(t, transform=transform, lower=lo, upper=hi, shared=shared)
        else:
            raise TuningError(f"tune entries must be gain names or GainSpec, got {t!r}")
        specs.append(spec.check())
    if not specs:
        raise TuningError(f"tune must name at least one gain of {', '.join(TUNABLE)}")
    names = [s.name for s in specs]
    if len(set(names)) != len(names):
        raise TuningError(f"tune names a gain twice: {names}")
    if bounds:
        raise TuningError(f"bounds given for gains that are not tuned: {sorted(bounds)}")
    if base is None:
        base = Gains()
    elif isinstance(base, Scenario):
        base = base.gains
        if np.ndim(base.Mm) == 2:  # batched scenario: start from the first run's gains
            base = jax.tree_util.tree_map(lambda a: np.asarray(a)[0], base)
    init = {}
    for s in specs:
        d = _diag(base, s.name)
        if s.shared:
            if not np.allclose(d, d[0], rtol=1e-12, atol=0):
                raise TuningError(f"{s.name}: shared=True needs a uniform diagonal, got "
                                  f"{d.tolist()}")
            d = d[:1]
        init[s.name] = jnp.asarray(s.inverse(d), dtype)
    return GainParametrization(tuple(specs), init)


# --- objective ------------------------------------------------------------------------------

@dataclasses.dataclass(frozen=True)
class Objective:
    """Weights and horizon of the tuning objective (see the module docstring).

    ``w_ise`` 1/(px² s), ``w_effort`` 1/(N² m² s), ``w_zone`` 1/(m² s): weights of
    ``metrics.ise``, ``metrics.effort``, ``metrics.zone_penalty``. ``extra``: pairs
    ``(weight, fn)`` with ``fn(rollout) -> scalar`` for one run (needs ``save_every > 0`` if it
    reads the trajectory). ``horizon`` (s): simulated duration (default: the scenario's; must
    be a whole number of steps). ``diverged_loss``: ``P``, the charge per diverged run.
    ``checkpoint_every``: remat chunk in steps for reverse mode (0: none; memory note in the
    module docstring). ``save_every``: trajectory decimation passed to :func:`jaxvs.simulate`.
    """

    w_ise: float = 1e-3
    w_effort: float = 1e-3
    w_zone: float = 1e5
    extra: tuple = ()
    horizon: float | None = None
    diverged_loss: float = 100.0
    checkpoint_every: int = 250
    save_every: int = 0

    def check(self):
        for name in ("w_ise", "w_effort", "w_zone", "diverged_loss"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v >= 0):
                raise TuningError(f"Objective.{name} must be a finite number >= 0, got {v!r}")
        if self.horizon is not None and not (isinstance(self.horizon, (int, float))
                                             and math.isfinite(self.horizon)
                                             and self.horizon > 0):
            raise TuningError(f"Objective.horizon must be a positive number of seconds, "
                              f"got {self.horizon!r}")
        for name in ("checkpoint_every", "save_every"):
            v = getattr(self, name)
            if not isinstance(v, int) or isinstance(v, bool) or v < 0:
                raise TuningError(f"Objective.{name} must be an integer >= 0, got {v!r}")
        for k, item in enumerate(self.extra):
            if not (isinstance(item, tuple) and len(item) == 2 and callable(item[1])
                    and isinstance(item[0], (int, float))):
                raise TuningError(f"Objective.extra[{k}] must be a pair (weight, fn(rollout)),"
                                  f" got {item!r}")
        return self

    def terms(self, rollout):
        """``{term: weighted value}`` for one run (scalars)."""
        m = rollout.metrics
        out = {"ise": self.w_ise * m.ise, "effort": self.w_effort * m.effort,
               "zone": self.w_zone * m.zone_penalty}
        for k, (w, fn) in enumerate(self.extra):
            out[f"extra{k}"] = w * jnp.asarray(fn(rollout), m.ise.dtype)
        return out

    def run_loss(self, rollout):
        """``J`` of one run (scalar)."""
        return sum(self.terms(rollout).values())


def batch_scenarios(scenarios, horizon=None) -> Scenario:
    """One scenario whose array leaves all carry a leading run axis ``n``.

    ``scenarios``: a :class:`~jaxvs.Scenario` (unbatched: ``n = 1``; batched as produced by
    :meth:`jaxvs.uncertainty.UncertaintyModel.sample`: every leaf has the leading axis) or a
    sequence of scenarios with equal static fields. ``horizon`` replaces ``duration``.
    Validated (concrete values) before anything is compiled.
    """
    if isinstance(scenarios, Scenario):
        sc = scenarios
        if np.ndim(sc.q0) == 1:
            sc = jax.tree_util.tree_map(lambda a: np.asarray(a, np.float64)[None], sc)
    elif isinstance(scenarios, Sequence) and scenarios and all(
            isinstance(s, Scenario) for s in scenarios):
        first = scenarios[0]
        for f in dataclasses.fields(first):
            if f.metadata.get("static"):
                vals = {getattr(s, f.name) for s in scenarios}
                if len(vals) > 1:
                    raise TuningError(f"all scenarios of a batch must share {f.name}, got "
                                      f"{sorted(map(str, vals))}")
        sc = jax.tree_util.tree_map(lambda *a: np.stack([np.asarray(x, np.float64) for x in a]),
                                    *scenarios)
    else:
        raise TuningError(f"scenarios must be a Scenario or a non-empty sequence of Scenarios, "
                          f"got {type(scenarios).__name__}")
    n = np.shape(sc.q0)[0]
    for leaf in jax.tree_util.tree_leaves(sc):
        if np.ndim(leaf) == 0 or np.shape(leaf)[0] != n:
            raise TuningError(f"a batched scenario needs a leading run axis of size {n} on "
                              f"every array leaf, got a leaf of shape {np.shape(leaf)}")
    if horizon is not None:
        sc = sc.replace(duration=float(horizon))
    try:
        validate(sc)
    except ScenarioError as exc:
        raise TuningError(f"invalid scenario for tuning: {exc}") from exc
    if sc.dtype == "float64" and not jax.config.jax_enable_x64:
        raise TuningError("dtype='float64' needs jax.config.update('jax_enable_x64', True)")
    return sc


def batch_size(batch: Scenario) -> int:
    """Number of runs of a batched scenario."""
    return int(np.shape(batch.q0)[0])


def plant_batch(base: Scenario, seed: int, n: int, percent: float = 20.0) -> Scenario:
    """``n`` Monte Carlo plants around ``base``: ``m1, m2, lc1, lc2, I1, I2`` each scaled by
    ``1 + percent/100 · U[-1, 1]``, run ``i`` from ``fold_in(PRNGKey(seed), i)`` (via
    :class:`jaxvs.uncertainty.UncertaintyModel`); ``theta_hat0`` stays the controller's
    nominal prior (SPEC §7)."""
    from .uncertainty import Uniform, UncertaintyModel

    model = UncertaintyModel({f"plant.{k}": Uniform(percent)
                              for k in ("m1", "m2", "lc1", "lc2", "I1", "I2")})
    return model.sample(base, int(seed), np.arange(n))


def _run_losses(pmap: GainParametrization, objective: Objective, params, batch, valid=None):
    """Per-run ``J_i`` (n,) and metrics for tuned ``params``; where ``valid`` (n,) bool is
    given, masked runs use their own stop-gradient scenario gains (first ``where``)."""

    def one(sc, ok):
        tuned = pmap.apply(params, sc.gains)
        if ok is not None:
            tuned = jax.tree_util.tree_map(
                lambda a, b: jnp.where(ok, a, jax.lax.stop_gradient(b)), tuned, sc.gains)
        r = simulate(sc.replace(gains=tuned), save_every=objective.save_every,
                     checkpoint_every=objective.checkpoint_every)
        return objective.run_loss(r), r.metrics

    if valid is None:
        return jax.vmap(lambda sc: one(sc, None))(batch)
    return jax.vmap(one)(batch, valid)


def _masked_mean(objective, J, valid):
    """The batch objective from per-run ``J`` and ``valid`` (second ``where``)."""
    n = J.shape[0]
    n_valid = jnp.sum(valid)
    total = jnp.sum(jnp.where(valid, J, 0.0))
    return total / jnp.maximum(n_valid, 1) + objective.diverged_loss * (n - n_valid) / n


def _validity(J, metrics):
    return (metrics.status == 0) & jnp.isfinite(J)


def _value_impl(pmap, objective, params, batch):
    J, metrics = _run_losses(pmap, objective, params, batch)
    valid = _validity(J, metrics)
    info = {"J": J, "valid": valid, "n_masked": jnp.sum(~valid), "metrics": metrics}
    return _masked_mean(objective, J, valid), info


def _grad_impl(pmap, objective, mode, params, batch, valid):
    """Gradient of the batch objective with the mask ``valid`` (n,) held fixed."""

    def loss(p):
        J, metrics = _run_losses(pmap, objective, p, batch, valid)
        return _masked_mean(objective, J, valid), (J, metrics)

    if mode == "reverse":
        (val, (J, metrics)), g = jax.value_and_grad(loss, has_aux=True)(params)
        return val, g
    flat, unravel = ravel_pytree(params)
    return None, unravel(jax.jacfwd(lambda f: loss(unravel(f))[0])(flat))


# Module-level jits with the parametrisation, objective and mode static: every BatchObjective
# (and tune, evaluate) with equal settings and batch shape shares one compiled program.
_value_jit = jax.jit(_value_impl, static_argnums=(0, 1))
_grad_jit = jax.jit(_grad_impl, static_argnums=(0, 1, 2))


def _value_and_grad(pmap, objective, mode, params, batch):
    # Pre-pass (forward only, its own compiled program) decides which runs are masked at
    # these parameters; the gradient program then holds that mask fixed.
    val0, info = _value_jit(pmap, objective, params, batch)
    val, g = _grad_jit(pmap, objective, mode, params, batch, info["valid"])
    return (val0 if val is None else val), g, info


class BatchObjective:
    """The differentiable batch objective ``J_batch(params)`` for fixed scenarios.

    ``value(params)`` returns ``(J_batch, info)``, ``value_and_grad(params)`` returns
    ``(J_batch, grad, info)`` (``grad`` the same pytree as ``params``); ``info`` holds the
    per-run ``J`` (n,), ``valid`` (n,) bool, ``n_masked`` and the per-run ``metrics``
    (:class:`~jaxvs.Metrics` with (n,) leaves). Both are jitted with the settings static, so
    nothing recompiles when only parameter values change.
    """

    def __init__(self, pmap: GainParametrization, scenarios, objective: Objective | None = None,
                 *, mode: str = "reverse"):
        self.objective = (objective or Objective()).check()
        if mode not in MODES:
            raise TuningError(f"mode must be one of {MODES}, got {mode!r}")
        self.pmap = pmap
        self.batch = batch_scenarios(scenarios, self.objective.horizon)
        self.n = batch_size(self.batch)
        if mode == "auto":
            mode = "forward" if self.n * pmap.size <= AUTO_FORWARD_MAX else "reverse"
        self.mode = mode

    def value(self, params):
        """``(J_batch, info)`` at ``params`` (forward only)."""
        return _value_jit(self.pmap, self.objective, params, self.batch)

    def value_and_grad(self, params):
        """``(J_batch, grad, info)``; masked runs contribute no gradient."""
        return _value_and_grad(self.pmap, self.objective, self.mode, params, self.batch)


def evaluate(gains_or_params, scenarios, objective: Objective | None = None,
             pmap: GainParametrization | None = None):
    """Forward evaluation of the batch objective for given gains.

    ``gains_or_params``: unconstrained parameters of ``pmap``, or a :class:`~jaxvs.Gains`
    applied to every run. Returns a dict with ``objective`` (J_batch), ``n_diverged``, the mean
    weighted ``terms`` over valid runs and the mean raw metrics over valid runs.
    """
    objective = (objective or Objective()).check()
    batch = batch_scenarios(scenarios, objective.horizon)
    if isinstance(gains_or_params, Gains):
        n = batch_size(batch)
        g = jax.tree_util.tree_map(
            lambda a: np.broadcast_to(np.asarray(a, np.float64), (n, *np.shape(a))).copy(),
            gains_or_params)
        batch = batch.replace(gains=g)
        pmap = GainParametrization((), {})
        params = {}
    else:
        if pmap is None:
            raise TuningError("evaluate: pmap is needed when parameters are given")
        params = gains_or_params
    val, info = _value_jit(pmap, objective, params, batch)
    return _summarise(objective, val, info)


def _summarise(objective, val, info):
    valid = np.asarray(info["valid"])
    m = jax.tree_util.tree_map(np.asarray, info["metrics"])
    mean = lambda a: float(np.mean(a[valid])) if valid.any() else float("nan")  # noqa: E731
    metrics = {k: mean(getattr(m, k)) for k in ("ise", "effort", "zone_penalty", "max_err",
                                                 "min_clearance", "max_tau")}
    terms = {"ise": objective.w_ise * metrics["ise"],
             "effort": objective.w_effort * metrics["effort"],
             "zone": objective.w_zone * metrics["zone_penalty"]}
    return {"objective": float(val), "n_runs": int(valid.size),
            "n_diverged": int((~valid).sum()), "terms": terms, "metrics": metrics,
            "J_runs": np.asarray(info["J"], np.float64).tolist()}


# --- training loop -----------------------------------------------------------------------

@dataclasses.dataclass(frozen=True)
class TuneResult:
    """Outcome of :func:`tune`. ``params``: the best parameters seen (lowest training
    objective); ``gains``: their diagonal values ``{name: [...]}``; ``history``: per iteration
    ``loss``, ``n_masked``, ``grad_norm``, ``lr``; ``n_simulations``: closed-loop runs
    differentiated (``iters × batch``); timings in seconds (``compile_s`` includes the first
    step)."""

    params: dict
    gains: dict
    pmap: GainParametrization
    final_params: dict
    history: dict
    n_simulations: int
    best_iter: int
    compile_s: float
    run_s: float
    mode: str = "reverse"

    def tuned_gains(self, gains: Gains | None = None) -> Gains:
        """``gains`` (default the paper's :class:`~jaxvs.Gains`) with the tuned diagonals."""
        return jax.tree_util.tree_map(np.asarray, self.pmap.apply(
            self.params, Gains() if gains is None else gains))


def _tree_norm(tree):
    """Global L2 norm of a pytree."""
    return jnp.sqrt(sum(jnp.sum(jnp.square(x)) for x in jax.tree_util.tree_leaves(tree)))


def make_optimizer(lr: float = 0.1, iters: int = 40, *, schedule: str = "cosine",
                   clip: float | None = 1.0, optimizer: str = "adam"):
    """Optax chain: global-norm gradient clipping (``clip``, None: off), then ``optimizer``
    (``"adam"``, ``"sgd"``, ``"adamw"``) on a learning-rate ``schedule``: ``"cosine"`` (decay
    from ``lr`` to ``lr/10`` over ``iters``), ``"warmup_cosine"`` (10 % linear warm-up), or
    ``"constant"``. Returns ``(optax.GradientTransformation, schedule_fn)``."""
    if not (isinstance(lr, (int, float)) and math.isfinite(lr) and lr > 0):
        raise TuningError(f"lr must be a positive number, got {lr!r}")
    _check_iters(iters)
    if schedule == "cosine":
        sched = optax.cosine_decay_schedule(lr, iters, alpha=0.1)
    elif schedule == "warmup_cosine":
        sched = optax.warmup_cosine_decay_schedule(0.0, lr, max(1, iters // 10), iters,
                                                   end_value=0.1 * lr)
    elif schedule == "constant":
        sched = optax.constant_schedule(lr)
    else:
        raise TuningError(f"schedule must be 'cosine', 'warmup_cosine' or 'constant', "
                          f"got {schedule!r}")
    opts = {"adam": optax.adam, "sgd": optax.sgd, "adamw": optax.adamw}
    if optimizer not in opts:
        raise TuningError(f"optimizer must be one of {tuple(opts)}, got {optimizer!r}")
    chain = [] if clip is None else [optax.clip_by_global_norm(_check_clip(clip))]
    return optax.chain(*chain, opts[optimizer](sched)), sched


def _check_clip(clip):
    if not (isinstance(clip, (int, float)) and math.isfinite(clip) and clip > 0):
        raise TuningError(f"clip must be a positive number or None, got {clip!r}")
    return clip


def _check_iters(iters):
    if not isinstance(iters, (int, np.integer)) or isinstance(iters, bool) or iters < 1:
        raise TuningError(f"iters must be an integer >= 1, got {iters!r}")


def tune(scenarios, tune_spec="Lambda,K", objective: Objective | None = None, *,
         iters: int = 40, lr: float = 0.1, schedule: str = "cosine", clip: float | None = 1.0,
         optimizer=None, mode: str = "auto", pmap: GainParametrization | None = None,
         shared: bool = False, transform: str = "log", bounds: Mapping | None = None,
         progress: bool = True, callback: Callable | None = None) -> TuneResult:
    """Tune gains by gradient descent on the batch objective.

    ``scenarios``: a scenario, a batched scenario or a sequence (see :func:`batch_scenarios`);
    tuning starts from their (first run's) gains. ``tune_spec``, ``shared``, ``transform``,
    ``bounds``: what to tune and how (see :func:`parametrize`; ignored when ``pmap`` is
    given). ``objective``: weights, horizon,
    checkpointing. ``iters`` gradient steps with ``optimizer`` (an optax
    ``GradientTransformation``; default :func:`make_optimizer` (Adam, clipping ``clip``,
    ``schedule`` from ``lr``)). ``mode``: ``"reverse"``, ``"forward"`` or ``"auto"`` (module
    docstring; the choice made is ``TuneResult.mode``).
    ``callback(i, loss, info)`` is called after each evaluation. Every input is checked before
    anything compiles.
    """
    _check_iters(iters)
    objective = (objective or Objective()).check()
    if mode not in MODES:
        raise TuningError(f"mode must be one of {MODES}, got {mode!r}")
    if optimizer is None:
        optimizer, sched = make_optimizer(lr, iters, schedule=schedule, clip=clip)
    else:
        sched = None
    if pmap is None:
        first = scenarios if isinstance(scenarios, Scenario) else scenarios[0]
        dtype = np.float64 if first.dtype == "float64" else np.float32
        pmap = parametrize(tune_spec, first, transform=transform, bounds=bounds, shared=shared,
                           dtype=dtype)
    fobj = BatchObjective(pmap, scenarios, objective, mode=mode)

    @jax.jit
    def update(params, opt_state, g):
        updates, opt_state = optimizer.update(g, opt_state, params)
        return optax.apply_updates(params, updates), opt_state, _tree_norm(g)

    from tqdm.auto import tqdm

    params = pmap.init
    opt_state = optimizer.init(params)
    hist = {"loss": [], "n_masked": [], "grad_norm": [], "lr": []}
    best = (math.inf, params, -1)
    t0 = time.perf_counter()
    compile_s = 0.0
    bar = tqdm(range(iters), desc="tune", disable=not progress, leave=True)
    for i in bar:
        val, g, info = fobj.value_and_grad(params)
        new_params, opt_state, gnorm = update(params, opt_state, g)
        val = float(val)
        if i == 0:
            compile_s = time.perf_counter() - t0
        nm = int(info["n_masked"])
        hist["loss"].append(val)
        hist["n_masked"].append(nm)
        hist["grad_norm"].append(float(gnorm))
        hist["lr"].append(float(sched(i)) if sched is not None else float("nan"))
        if val < best[0]:
            best = (val, params, i)
        bar.set_postfix(loss=f"{val:.4g}", masked=nm)
        if callback is not None:
            callback(i, val, info)
        params = new_params
    # The last update has not been evaluated yet: one forward pass decides if it is the best.
    last_val, _ = fobj.value(params)
    if float(last_val) < best[0]:
        best = (float(last_val), params, iters)
    run_s = time.perf_counter() - t0 - compile_s
    bar.close()
    return TuneResult(params=best[1], gains=pmap.gains_dict(best[1]), pmap=pmap,
                      final_params=params,
                      history=hist, n_simulations=iters * fobj.n, best_iter=best[2],
                      compile_s=compile_s, run_s=run_s, mode=fobj.mode)


# --- grid sweep baseline ------------------------------------------------------------------

def grid_counts(n_dims: int, budget: int):
    """Points per dimension, as even as possible, with product <= ``budget`` (>= 1 each)."""
    if n_dims < 1 or budget < 1:
        raise TuningError(f"grid needs n_dims >= 1 and budget >= 1, got {n_dims}, {budget}")
    k = max(1, int(math.floor(budget ** (1.0 / n_dims) + 1e-9)))
    counts = [k] * n_dims
    for d in range(n_dims):  # grow dimensions one at a time while the budget allows
        if math.prod(counts) // counts[d] * (counts[d] + 1) <= budget:
            counts[d] += 1
    return counts


def grid_search(pmap: GainParametrization, scenarios, objective: Objective | None = None, *,
                budget: int, span: float = 4.0, tied: bool = True, chunk: int = 8):
    """Best point of a log-spaced grid over the tuned gains of ``pmap``.

    ``tied=True`` (default): one grid axis per tuned gain, a common factor on its whole
    diagonal (the grid a practitioner sweeps: "scale Lambda, K, Kk"); ``tied=False``: one axis
    per tuned scalar. With ``p`` axes, axis ``j`` gets ``c_j = grid_counts(p, budget)[j]``
    factors at the centres of ``c_j`` equal log-cells of ``[1/span, span]`` (``c = 1``: the
    starting value itself; ``c = 3``: ``span^(-2/3), 1, span^(2/3)``), clipped inside the
    bounds; so at most ``budget`` points, each simulated on the whole batch (``budget × batch``
    closed-loop runs, forward only), by ``jax.vmap`` over ``chunk`` grid points at a time.
    Returns ``params``/``gains`` of the best point, its training ``objective``, ``counts``,
    ``n_points``, ``n_simulations``, ``run_s`` (compile included) and ``all_objectives``.
    """
    objective = (objective or Objective()).check()
    if not (isinstance(span, (int, float)) and span > 1):
        raise TuningError(f"span must be a number > 1, got {span!r}")
    if not isinstance(budget, (int, np.integer)) or budget < 1:
        raise TuningError(f"budget must be an integer >= 1, got {budget!r}")
    batch = batch_scenarios(scenarios, objective.horizon)
    flat0, unravel = ravel_pytree(pmap.init)
    # axes: (spec, index into its diagonal or None for the whole diagonal, start values)
    axes = []
    for s in pmap.specs:
        v0 = np.atleast_1d(np.asarray(s.forward(pmap.init[s.name]), np.float64))
        if tied:
            axes.append((s, None, v0))
        else:
            axes.extend((s, k, v0) for k in range(v0.size))
    counts = grid_counts(len(axes), budget)
    factors = [span ** ((2.0 * np.arange(c) + 1.0) / c - 1.0) for c in counts]
    mesh = np.stack([m.ravel() for m in np.meshgrid(*factors, indexing="ij")], -1)
    points = []
    for row in mesh:
        vals = {s.name: np.atleast_1d(np.asarray(s.forward(pmap.init[s.name]), np.float64)).copy()
                for s in pmap.specs}
        for (s, k, v0), f in zip(axes, row):
            if k is None:
                vals[s.name] = v0 * f
            else:
                vals[s.name][k] = v0[k] * f
        for s in pmap.specs:
            lo = -np.inf if s.lower is None else s.lower * (1 + 1e-6)
            hi = np.inf if s.upper is None else s.upper * (1 - 1e-6)
            vals[s.name] = np.clip(vals[s.name], lo, hi)
        p = {s.name: np.asarray(s.inverse(vals[s.name]), np.float64) for s in pmap.specs}
        points.append(np.asarray(ravel_pytree(p)[0]))
    flat_pts = jnp.asarray(np.stack(points), flat0.dtype)

    @jax.jit
    def eval_chunk(pts, batch):
        def one(f):
            J, metrics = _run_losses(pmap, objective, unravel(f), batch)
            return _masked_mean(objective, J, _validity(J, metrics))
        return jax.vmap(one)(pts)

    t0 = time.perf_counter()
    vals = []
    n_pts = flat_pts.shape[0]
    for i in range(0, n_pts, chunk):
        pts = flat_pts[i:i + chunk]
        if pts.shape[0] < chunk:  # pad to one compiled shape
            pts = jnp.concatenate([pts, jnp.repeat(pts[-1:], chunk - pts.shape[0], 0)])
        vals.append(np.asarray(eval_chunk(pts, batch))[:min(chunk, n_pts - i)])
    vals = np.concatenate(vals)
    k = int(np.nanargmin(vals))
    best = unravel(flat_pts[k])
    return {"params": best, "gains": pmap.gains_dict(best), "objective": float(vals[k]),
            "counts": counts, "tied": tied, "n_points": int(n_pts),
            "n_simulations": int(n_pts) * batch_size(batch),
            "run_s": time.perf_counter() - t0, "all_objectives": vals.tolist()}


__all__ = ["TUNABLE", "TuningError", "GainSpec", "GainParametrization", "parametrize",
           "Objective", "BatchObjective", "batch_scenarios", "plant_batch", "evaluate",
           "make_optimizer", "tune", "TuneResult", "grid_counts", "grid_search"]
