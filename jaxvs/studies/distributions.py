"""The distributions an uncertainty model draws a field from (:mod:`jaxvs.studies.uncertainty`):
:class:`Uniform` (a percentage or bounds), :class:`Normal`, :class:`LogNormal` and
:class:`Fixed`. Each checks its own parameters (:meth:`check`, naming the field) and maps a
standard draw (uniform on ``[-1, 1]`` or normal) to the field's value (``transform``)."""

from __future__ import annotations
from jax.typing import ArrayLike

import dataclasses

import numpy as np

from ..errors import UncertaintyError


def _arr(x, what):
    """A distribution parameter as float64: a real number or an array of them (NumPy
    scalars too), never a string or a bool (``Uniform(True)`` is not ±1 %)."""
    try:
        raw = np.asarray(x)
        a = np.asarray(x, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise UncertaintyError(f"{what} must be a real number or array, got {x!r}") from exc
    if raw.dtype.kind not in "iuf":
        kind = "a bool" if raw.dtype.kind == "b" else f"of type {type(x).__name__}"
        raise UncertaintyError(f"{what} must be a real number or array of real numbers, got "
                               f"{x!r} ({kind})")
    if not np.all(np.isfinite(a)):
        raise UncertaintyError(f"{what} must be finite, got {x!r}")
    return a


@dataclasses.dataclass(frozen=True)
class Uniform:
    """Uniform: ``nominal (1 + percent/100 · u)``, ``u ~ U[-1, 1]`` (``Uniform(20)`` is ±20 %),
    or, with ``low``/``high`` instead, ``U[low, high]`` in the field's units."""

    percent: ArrayLike = None
    low: ArrayLike = None
    high: ArrayLike = None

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

    std: ArrayLike
    mean: ArrayLike = None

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

    sigma: ArrayLike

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

    value: ArrayLike

    def check(self, what):
        _arr(self.value, f"{what}: Fixed value")



DISTRIBUTIONS = (Uniform, Normal, LogNormal, Fixed)
