"""A chunk of runs on this process's devices: padding to :data:`LANE`, the compiled
``jit(vmap(simulate))`` of each device (cached by batch structure, shapes and device), noise
keys, launch and collection.

A chunk of ``n`` runs on ``n_devices`` devices is padded to ``n_devices * per`` runs,
``per = per_device_batch(n, n_devices)`` (a multiple of :data:`LANE`), split into equal
slices, one per device, each placed on its device (:class:`jax.sharding.SingleDeviceSharding`)
and run by that device's compiled program, all devices at once (asynchronous dispatch). The
one-process and multi-process loop (:func:`jaxvs.studies.run_study`) and a worker of an
executor (:mod:`jaxvs.studies.executor`) run a chunk through the same functions, so a run's
metrics are the same bits wherever it ran (same platform and jaxlib).
"""

from __future__ import annotations

import threading
import time
from concurrent.futures import ThreadPoolExecutor

import jax
import numpy as np
from jax.sharding import SingleDeviceSharding

from .._memory import ensure_room, register
from ..errors import StudyError
from ..sim.batch import take
from ..sim.rollout import METRIC_NAMES, simulate

# Runs per device are padded to a multiple of LANE. On XLA:CPU (256-bit vectors: 8 float32
# or 4 float64 lanes) a per-device batch that is not a multiple of 8 rounds some runs
# differently (the vector loop's remainder, measured for sizes 9, 10 and 12); multiples of 8
# gave bitwise equal runs for every size and lane position tried (docs/bad_inputs.md).
LANE = 8


def numerics():
    """What a study's float results depend on beyond its config: platform, device kind and
    jaxlib (recorded in the config; a resume refuses to mix them, and so does a study run on
    the workers of an executor)."""
    d = jax.devices()[0]
    from .._io import _version

    return {"platform": d.platform, "device_kind": d.device_kind,
            "jaxlib": _version("jaxlib"), "lane": LANE}


def per_device_batch(n, n_devices):
    """Runs per device for a chunk of ``n`` runs: the least multiple of :data:`LANE` that
    holds ``n / n_devices``."""
    return LANE * max(1, -(-n // (n_devices * LANE)))


def has_noise(batch):
    """(n,) whether each run of a batch draws pixel noise."""
    return np.asarray(batch.sensor.pixel_noise) > 0


def check_noise(batch, idx, noisy, why):
    """Refuse a run with ``sensor.pixel_noise > 0`` in a study set up without noise."""
    loud = has_noise(batch)
    if not noisy and loud.any():
        raise StudyError(f"run {int(idx[np.argmax(loud)])}: sensor.pixel_noise > 0 in a "
                         f"study set up without pixel noise ({why}); pass noisy=True "
                         f"(and a noise_seed)")


def noise_keys(idx, size, noise_seed, noise_index=None):
    """``(size, 2)`` noise keys of runs ``idx`` padded to ``size`` (the padding repeats the
    first run): run ``i`` draws from ``fold_in(PRNGKey(noise_seed), i)`` (``noise_index[i]``
    with ``noise_index``)."""
    pidx = np.concatenate([idx, np.repeat(idx[:1], size - idx.size)])
    if noise_index is not None:
        pidx = noise_index[pidx]
    base_key = jax.random.PRNGKey(int(noise_seed))
    return np.asarray(jax.vmap(lambda i: jax.random.fold_in(base_key, i))(pidx))


def host(tree):
    return jax.tree_util.tree_map(np.asarray, tree)


# --- compiled programs -----------------------------------------------------------------------

_COMPILED = {}  # {(signature, device id): executable}, until jaxvs.release_programs()
register(_COMPILED.clear)
_OUT_SHAPES = {}
_LOCK = threading.Lock()  # a worker with several threads compiles a program once


def _metrics_of(sc, key):
    return simulate(sc, save_every=0, key=key).metrics


def _specs(batch, noisy, device=None):
    sh = None if device is None else SingleDeviceSharding(device)
    spec = lambda a: jax.ShapeDtypeStruct(np.shape(a), np.asarray(a).dtype,  # noqa: E731
                                          sharding=sh)
    n = np.shape(jax.tree_util.tree_leaves(batch)[0])[0]
    keys = jax.ShapeDtypeStruct((n, 2), np.uint32, sharding=sh) if noisy else None
    return jax.tree_util.tree_map(spec, batch), keys


def _fn(noisy):
    # XLA's default vector width: the bitwise independence of the per-device batch (LANE)
    # is measured for it (512-bit vectors, jaxvs.compiler_options(), round a batch of 8
    # differently from one of 16)
    return jax.jit(jax.vmap(_metrics_of, in_axes=(0, 0 if noisy else None)))


def _signature(batch, noisy):
    leaves = jax.tree_util.tree_leaves(batch)
    return (jax.tree_util.tree_structure(batch),
            tuple((np.shape(a), np.asarray(a).dtype) for a in leaves), noisy)


def programs(batch, noisy, devices):
    """AOT-compiled ``jit(vmap(simulate))`` for a per-device batch like ``batch`` on every
    device of ``devices`` (``[(slot, device)]``), cached; returns ``({slot: executable},
    compile seconds)`` (0 on a cache hit). The devices compile in parallel threads."""
    sig = _signature(batch, noisy)
    t0 = time.perf_counter()
    ensure_room()
    with _LOCK:
        todo = [(g, d) for g, d in devices if (sig, d.id) not in _COMPILED]
        if todo:
            fn = _fn(noisy)
            lowered = [fn.lower(*_specs(batch, noisy, d)) for _, d in todo]
            with ThreadPoolExecutor(len(todo)) as pool:  # XLA compiles without the GIL
                exes = list(pool.map(lambda low: low.compile(), lowered))
            for (g, d), exe in zip(todo, exes):
                _COMPILED[(sig, d.id)] = exe
    return ({g: _COMPILED[(sig, d.id)] for g, d in devices},
            time.perf_counter() - t0 if todo else 0.0)


def _out_shapes(batch, noisy):
    """The metrics' shapes and dtypes for a per-device batch like ``batch`` (for the slices
    of devices that get no real run and are not run)."""
    sig = _signature(batch, noisy)
    if sig not in _OUT_SHAPES:
        _OUT_SHAPES[sig] = jax.eval_shape(_fn(noisy), *_specs(batch, noisy))
    return _OUT_SHAPES[sig]


# --- one chunk -------------------------------------------------------------------------------

def launch(batch, n, local, n_dev, keys, compiled=programs):
    """Dispatch a chunk (asynchronously): ``batch`` its ``n`` runs padded to
    ``per_device_batch(n, n_dev) * n_dev`` (:func:`jaxvs.sim.batch.pad`), ``keys`` their
    noise keys or None, ``local`` this process's ``[(slot, device)]`` of the ``n_dev``
    devices; ``compiled`` gives the executables (:func:`programs`). Returns ``(launched,
    compile s, runs simulated)``, ``launched`` for :func:`collect`."""
    per = per_device_batch(n, n_dev)
    noisy = keys is not None
    one = take(batch, np.arange(per))
    work = [(g, d) for g, d in local if g * per < n]  # others hold padding only
    exes, t_c = compiled(one, noisy, work)
    outs = {}
    for g, d in work:
        sl = np.arange(g * per, (g + 1) * per)
        x = jax.device_put(take(batch, sl), d)
        k = jax.device_put(keys[sl], d) if noisy else None
        outs[g] = exes[g](x, k)
    r = np.asarray(batch.obstacle.r)[:n]
    shapes = _out_shapes(one, noisy) if len(work) < len(local) else None
    return (outs, shapes, r), t_c, min(n_dev, -(-n // per)) * per


def local_metrics(launched, local):
    """The metrics of this process's slots of a launched chunk (waits for them), in slot
    order; a slot that got no real run gives zeros of the right shape."""
    outs, shapes, _ = launched
    parts = []
    for g, _ in local:
        if g in outs:
            parts.append(host(outs[g]))
        else:  # not run: a placeholder of the right shape, cut off by result()
            parts.append(jax.tree_util.tree_map(lambda a: np.zeros(a.shape, a.dtype), shapes))
    return jax.tree_util.tree_map(lambda *a: np.concatenate(a), *parts)


def result(m, n, launched):
    """A chunk's result ``{metric: (n,)}`` plus ``obstacle_r`` from the metrics ``m`` of
    every slot (in the global slot order)."""
    res = {k: np.asarray(getattr(m, k))[:n] for k in METRIC_NAMES}
    res["obstacle_r"] = launched[2]
    return res
