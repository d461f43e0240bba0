"""The training loop of the tuner: optax gradient steps on the batch objective."""

from __future__ import annotations

import dataclasses
import math
import time
from typing import Callable, Mapping, Sequence

import jax
import jax.numpy as jnp
import numpy as np

from .._checks import is_finite_number, is_integer
from ..errors import TuningError
from ..sim.scenario import Scenario
from .objective import MODES, BatchObjective, Objective, _renamed
from ..sim.batch import take
from .parametrization import GainParametrization, display, parametrize


@dataclasses.dataclass(frozen=True)
class TuneResult:
    """Outcome of :func:`tune`. ``params``: the best parameters seen (lowest training
    objective); ``gains``: their diagonal values ``{name: [...]}``; ``history``: per iteration
    ``loss``, ``n_masked``, ``grad_norm``, ``lr``; ``n_simulations``: closed-loop runs
    differentiated (``iters × batch``); timings in seconds (``compile_s`` includes the first
    step); ``base``: the first run tuned (unbatched), the default of :meth:`tuned_gains`."""

    params: dict
    gains: dict
    parametrization: GainParametrization
    final_params: dict
    history: dict
    n_simulations: int
    best_iter: int
    compile_s: float
    run_s: float
    mode: str = "reverse"
    base: Scenario | None = None

    def tuned_gains(self, base: Scenario | None = None) -> dict:
        """The tuned gain set ``{name: value}`` (float64 NumPy, whole leaves) of ``base``
        (default the first run tuned, :attr:`base`; the paper's scenario without one) with
        the tuned diagonals: the gains with a short name and the tuned leaves, keyed by the
        names given (:func:`~jaxvs.tuning.parametrization.display`), as
        :func:`~jaxvs.tuning.evaluate` and ``tuned_gains.json`` take them."""
        base = self.base if base is None else base
        base = Scenario() if base is None else base
        pz = self.parametrization
        return display(pz.gain_set(self.params, base), pz.names)

    def tuned_scenario(self, base: Scenario | None = None) -> Scenario:
        """``base`` (default :attr:`base`) with the tuned diagonals."""
        base = self.base if base is None else base
        return self.parametrization.apply(self.params, Scenario() if base is None else base)


def _tree_norm(tree):
    """Global L2 norm of a pytree."""
    return jnp.sqrt(sum(jnp.sum(jnp.square(x)) for x in jax.tree_util.tree_leaves(tree)))


def make_optimizer(lr: float = 0.1, iters: int = 40, *, schedule: str = "cosine",
                   clip: float | None = 1.0, optimizer: str = "adam"):
    """Optax chain: global-norm gradient clipping (``clip``, None: off), then ``optimizer``
    (``"adam"``, ``"sgd"``, ``"adamw"``) on a learning-rate ``schedule``: ``"cosine"`` (decay
    from ``lr`` to ``lr/10`` over ``iters``), ``"warmup_cosine"`` (10 % linear warm-up), or
    ``"constant"``. Returns ``(optax.GradientTransformation, schedule_fn)``."""
    if not (is_finite_number(lr) and lr > 0):
        raise TuningError(f"lr must be a positive number, got {lr!r}")
    _check_iters(iters)
    import optax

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
    if not (is_finite_number(clip) and clip > 0):
        raise TuningError(f"clip must be a positive number or None, got {clip!r}")
    return clip


def _check_iters(iters):
    if not is_integer(iters) or iters < 1:
        raise TuningError(f"iters must be an integer >= 1, got {iters!r}")


def tune(scenarios, tune_spec="Lambda,K", objective: Objective | None = None, *,
         iters: int = 40, lr: float = 0.1, schedule: str = "cosine", clip: float | None = 1.0,
         optimizer=None, mode: str = "auto", parametrization: GainParametrization | None = None,
         shared: bool = False, transform: str = "log", bounds: Mapping | None = None,
         progress: bool = True, callback: Callable | None = None, pmap=None) -> TuneResult:
    """Tune gains by gradient descent on the batch objective.

    Every input is checked before anything compiles.

    Args:
      scenarios: a scenario, a batched scenario or a sequence of scenarios (the batch), or
        a sequence of batched scenarios with different static fields (groups, each compiled
        once; the objective is the mean of the groups' batch objectives,
        :class:`~jaxvs.tuning.BatchObjective`); tuning starts from their (first run's)
        gains.
      tune_spec: the gains to tune, e.g. ``"Lambda,K"``, or a law's own leaves
        ``"controller.Kd,controller.Kp"`` (see :func:`parametrize`).
      objective: weights, horizon and checkpointing (default :class:`Objective`).
      iters: number of gradient steps.
      lr: peak learning rate of the default optimizer (log-gain units).
      schedule: learning-rate schedule of the default optimizer (:func:`make_optimizer`).
      clip: global gradient-norm clip of the default optimizer (None: off).
      optimizer: an optax ``GradientTransformation`` (default: Adam, ``clip``, ``schedule``).
      mode: ``"reverse"``, ``"forward"`` or ``"auto"`` (module docstring of
        :mod:`jaxvs.tuning.objective`; the choice made is ``TuneResult.mode``).
      parametrization: what to tune and how; overrides ``tune_spec``, ``shared``,
        ``transform`` and ``bounds``.
      shared: one scalar per gain instead of one per diagonal entry.
      transform: ``"log"`` or ``"softplus"`` map to positive values.
      bounds: ``{name: (lower, upper)}`` bounds of the tuned gains (either may be None).
      progress: show a progress bar.
      callback: ``callback(i, loss, info)`` after each evaluation.
      pmap: deprecated name of ``parametrization``.

    Returns:
      A :class:`TuneResult` holding the best parameters seen and the history.
    """
    import optax
    from .._progress import bar as progress_bar

    parametrization = _renamed(parametrization, pmap, "tune")
    _check_iters(iters)
    objective = (objective or Objective()).check()
    if mode not in MODES:
        raise TuningError(f"mode must be one of {MODES}, got {mode!r}")
    if optimizer is None:
        optimizer, sched = make_optimizer(lr, iters, schedule=schedule, clip=clip)
    else:
        sched = None
    if not (isinstance(scenarios, Scenario) or (
            isinstance(scenarios, Sequence) and not isinstance(scenarios, str) and scenarios
            and all(isinstance(s, Scenario) for s in scenarios))):
        raise TuningError(f"scenarios must be a Scenario (one run or a batch) or a non-empty "
                          f"sequence of Scenarios, e.g. plant_batch(paper_scenario(), 0, 8), "
                          f"got {type(scenarios).__name__} {scenarios!r:.80}")
    first = scenarios if isinstance(scenarios, Scenario) else scenarios[0]
    if parametrization is None:
        dtype = np.float64 if first.dtype == "float64" else np.float32
        parametrization = parametrize(tune_spec, first, transform=transform, bounds=bounds,
                                      shared=shared, dtype=dtype)
    fobj = BatchObjective(parametrization, scenarios, objective, mode=mode)

    @jax.jit
    def update(params, opt_state, g):
        updates, opt_state = optimizer.update(g, opt_state, params)
        return optax.apply_updates(params, updates), opt_state, _tree_norm(g)

    params = parametrization.init
    opt_state = optimizer.init(params)
    hist = {"loss": [], "n_masked": [], "grad_norm": [], "lr": []}
    best = (math.inf, params, -1)
    t0 = time.perf_counter()
    compile_s = 0.0
    bar = progress_bar(range(iters), desc="tune", show=progress, leave=True)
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
    return TuneResult(params=best[1], gains=parametrization.gains_dict(best[1]),
                      parametrization=parametrization, final_params=params, history=hist,
                      n_simulations=iters * fobj.n, best_iter=best[2], compile_s=compile_s,
                      run_s=run_s, mode=fobj.mode,
                      base=take(first, 0) if np.ndim(first.q0) == 2 else first)
