"""Uncertainty model for Monte Carlo studies: distributions over scenario quantities.

A model maps dotted scenario names to distributions, e.g. ::

    model = UncertaintyModel({
        "plant.m1": Uniform(20),                      # ±20 % around the nominal value
        "plant.payload": Uniform(low=0.0, high=1.0),  # kg, absolute bounds
        "q0": Normal(np.radians(3)),                  # rad, per joint
        "camera.depth": LogNormal(0.1),               # median = nominal
        "path.omega": Fixed(1.2),
    })
    batch = model.sample(paper_scenario(), key, np.arange(1000))

Every distribution is stated relative to the *nominal* value of its field in the base
scenario (except the absolute forms ``Uniform(low=, high=)``, ``Normal(std, mean=)`` and
``Fixed``). Vector fields (``q0`` (2,), ``path.center`` (2,), ``obstacle.center`` (2,),
``theta_hat0`` (7,)) get independent draws per component; parameters broadcast to the field
shape. ``camera.*`` is the *true* camera; the controller's ``camera_model`` stays nominal, so
sampling it is a calibration error (SPEC §3). Sampling ``plant.*`` changes the true plant
only; ``theta_hat0`` is the controller's prior and is sampled on its own (SPEC §7).

Keyed sampling: the draw for run ``i`` and field ``name`` comes from
``fold_in(fold_in(key, i), crc32(name))``, so a run's sample does not depend on the batch,
the chunk, the device count, or which other fields are sampled. The standard draws
(``U[-1, 1]``, ``N(0, 1)``) are float32 whatever ``jax_enable_x64`` says; the transform to
field values is float64 NumPy.
"""

from __future__ import annotations

import dataclasses
import zlib
from typing import Mapping

import jax
import jax.numpy as jnp
import numpy as np

from .errors import ScenarioError, UncertaintyError
from .scenario import Scenario, _field_values, validate

# The documented quantities; any other array leaf of Scenario may be sampled as well.
COMMON_FIELDS = ("plant.m1", "plant.m2", "plant.lc1", "plant.lc2", "plant.I1", "plant.I2",
                 "plant.payload", "theta_hat0", "q0", "path.center", "path.radius",
                 "path.omega", "obstacle.center", "camera.depth", "camera.scale")


_SAMPLERS = {}


def _arr(x, what):
    try:
        a = np.asarray(x, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise UncertaintyError(f"{what} must be a real number or array, got {x!r}") from exc
    if not np.all(np.isfinite(a)):
        raise UncertaintyError(f"{what} must be finite, got {x!r}")
    return a


@dataclasses.dataclass(frozen=True)
class Uniform:
    """Uniform: ``nominal (1 + percent/100 · u)``, ``u ~ U[-1, 1]`` (``Uniform(20)`` is ±20 %),
    or, with ``low``/``high`` instead, ``U[low, high]`` in the field's units."""

    percent: object = None
    low: object = None
    high: object = None

    def check(self, what):
        if (self.percent is None) == (self.low is None and self.high is None):
            raise UncertaintyError(f"{what}: Uniform takes either percent or low and high")
        if self.percent is not None:
            if np.any(_arr(self.percent, f"{what}: Uniform percent") < 0):
                raise UncertaintyError(f"{what}: Uniform percent must be >= 0, "
                                       f"got {self.percent!r}")
            return
        if self.low is None or self.high is None:
            raise UncertaintyError(f"{what}: Uniform needs both low and high")
        if np.any(_arr(self.low, f"{what}: low") > _arr(self.high, f"{what}: high")):
            raise UncertaintyError(f"{what}: Uniform low must be <= high, got low={self.low!r},"
                                   f" high={self.high!r}")

    standard = "uniform"

    def transform(self, u, nominal):
        """From ``u ~ U[-1, 1]`` (float64 NumPy, field shape) to the field's value."""
        if self.percent is not None:
            return nominal * (1.0 + np.asarray(self.percent) / 100.0 * u)
        lo, hi = np.asarray(self.low), np.asarray(self.high)
        return 0.5 * (lo + hi) + 0.5 * (hi - lo) * u


@dataclasses.dataclass(frozen=True)
class Normal:
    """Normal: ``mean + std · n``, ``n ~ N(0, 1)``; ``mean`` defaults to the nominal value;
    ``std`` (>= 0) is in the field's units."""

    std: object
    mean: object = None

    def check(self, what):
        if np.any(_arr(self.std, f"{what}: Normal std") < 0):
            raise UncertaintyError(f"{what}: Normal std must be >= 0, got {self.std!r}")
        if self.mean is not None:
            _arr(self.mean, f"{what}: Normal mean")

    standard = "normal"

    def transform(self, n, nominal):
        mean = nominal if self.mean is None else np.asarray(self.mean)
        return mean + np.asarray(self.std) * n


@dataclasses.dataclass(frozen=True)
class LogNormal:
    """Log-normal: ``nominal · exp(sigma · n)``, ``n ~ N(0, 1)``; the median is the nominal
    value and the sign is kept (the natural choice for masses, lengths and depths)."""

    sigma: object

    def check(self, what):
        if np.any(_arr(self.sigma, f"{what}: LogNormal sigma") < 0):
            raise UncertaintyError(f"{what}: LogNormal sigma must be >= 0, got {self.sigma!r}")

    standard = "normal"

    def transform(self, n, nominal):
        return nominal * np.exp(np.asarray(self.sigma) * n)


@dataclasses.dataclass(frozen=True)
class Fixed:
    """The same ``value`` in every run (overrides the nominal value; set exactly, in
    float64, without drawing)."""

    value: object

    def check(self, what):
        _arr(self.value, f"{what}: Fixed value")



DISTRIBUTIONS = (Uniform, Normal, LogNormal, Fixed)


def field_names(sc: Scenario):
    """Dotted names of every array leaf of a scenario (``"plant.m1"``, ``"q0"``, …)."""
    return [name for name, _ in _field_values(sc)]


def get_field(sc: Scenario, name: str):
    """The value of the dotted field ``name`` of ``sc``."""
    obj = sc
    for part in name.split("."):
        obj = getattr(obj, part)
    return obj


def set_field(sc: Scenario, name: str, value) -> Scenario:
    """A copy of ``sc`` with the dotted field ``name`` replaced by ``value``."""
    head, _, rest = name.partition(".")
    if not rest:
        return sc.replace(**{head: value})
    return sc.replace(**{head: set_field(getattr(sc, head), rest, value)})


def _seed_key(key):
    """A typed-or-raw PRNG key from a key or an integer seed."""
    if isinstance(key, (int, np.integer)):
        return jax.random.PRNGKey(int(key))
    return key


@dataclasses.dataclass(frozen=True)
class UncertaintyModel:
    """Distributions over scenario fields: ``{dotted name: Uniform | Normal | LogNormal |
    Fixed}``. Checked on construction (unknown names, negative spreads, bad bounds)."""

    dists: Mapping[str, object]

    def __post_init__(self):
        known = set(field_names(Scenario()))
        for name, d in self.dists.items():
            if name not in known:
                raise UncertaintyError(
                    f"unknown scenario field {name!r} in the uncertainty model; valid names "
                    f"include {', '.join(COMMON_FIELDS)} (any array leaf of Scenario)")
            if not isinstance(d, DISTRIBUTIONS):
                raise UncertaintyError(f"{name}: expected one of Uniform, Normal, LogNormal, "
                                       f"Fixed, got {d!r}")
            d.check(name)

    def check_shapes(self, base: Scenario):
        """Raise if a distribution's parameters do not broadcast to their field's shape."""
        for name, d in self.dists.items():
            shape = np.shape(get_field(base, name))
            for f in dataclasses.fields(d):
                p = getattr(d, f.name)
                if p is not None and np.broadcast_shapes(np.shape(p), shape) != shape:
                    raise UncertaintyError(f"{name}: {type(d).__name__} {f.name} of shape "
                                           f"{np.shape(p)} does not fit the field shape {shape}")

    def sample(self, base: Scenario, key, indices) -> Scenario:
        """Scenarios for runs ``indices`` (int array (n,)): every array leaf gets a leading
        axis ``n`` (NumPy arrays; unsampled leaves are copies of ``base``). Run ``i`` draws
        from ``fold_in(key, i)``; ``key`` may be an integer seed."""
        self.check_shapes(base)
        indices = np.asarray(indices, dtype=np.int64).reshape(-1)
        if indices.size and (indices.min() < 0 or indices.max() >= 2**31):
            raise UncertaintyError("run indices must lie in [0, 2**31)")
        n = indices.size
        batch = jax.tree_util.tree_map(
            lambda a: np.broadcast_to(np.asarray(a, np.float64), (n, *np.shape(a))).copy(), base)
        if not self.dists or n == 0:
            return batch
        names = sorted(k for k, d in self.dists.items() if not isinstance(d, Fixed))
        shapes = {k: np.shape(get_field(base, k)) for k in self.dists}
        std = (_sampler(tuple((k, self.dists[k].standard, shapes[k]) for k in names))(
            _seed_key(key), indices.astype(np.uint32)) if names else {})
        for k, d in self.dists.items():
            if isinstance(d, Fixed):
                v = np.broadcast_to(np.asarray(d.value, np.float64), (n, *shapes[k])).copy()
            else:
                v = d.transform(np.asarray(std[k], np.float64),
                                np.asarray(get_field(base, k), np.float64))
            batch = set_field(batch, k, v)
        return batch

    def describe(self):
        """A JSON-able description (for configs and resume checks)."""
        return {k: {"dist": type(d).__name__, **{f.name: _jsonable(getattr(d, f.name))
                                                 for f in dataclasses.fields(d)}}
                for k, d in sorted(self.dists.items())}


def _jsonable(v):
    return None if v is None else np.asarray(v, np.float64).tolist()


def _sampler(spec):
    """``(key, indices (n,)) -> {name: (n, *shape)}`` standard float32 draws (``U[-1, 1]`` or
    ``N(0, 1)``) for ``spec = ((name, "uniform" | "normal", shape), ...)``: one jitted vmap
    over run indices, cached per spec. The draws do not depend on ``jax_enable_x64``; the
    transform to field values is done afterwards in float64 NumPy."""
    if spec not in _SAMPLERS:
        def one(key, i):
            k_run = jax.random.fold_in(key, i)
            out = {}
            for name, kind, shape in spec:
                k = jax.random.fold_in(k_run, zlib.crc32(name.encode()) & 0x7FFFFFFF)
                out[name] = (jax.random.uniform(k, shape, jnp.float32, -1.0, 1.0)
                             if kind == "uniform" else jax.random.normal(k, shape, jnp.float32))
            return out

        _SAMPLERS[spec] = jax.jit(jax.vmap(one, in_axes=(None, 0)))
    return _SAMPLERS[spec]


def validate_batch(batch: Scenario, indices=None) -> Scenario:
    """:func:`jaxvs.validate` on a batched scenario; on failure, the message also names the
    first offending run (its index from ``indices``, default position)."""
    try:
        return validate(batch)
    except ScenarioError as exc:
        n = np.shape(batch.q0)[0]
        ids = np.arange(n) if indices is None else np.asarray(indices)
        for j in range(n):
            one = jax.tree_util.tree_map(lambda a: np.asarray(a)[j], batch)
            try:
                validate(one)
            except ScenarioError as exc1:
                raise ScenarioError(f"run {int(ids[j])}: {exc1}") from exc
        raise
