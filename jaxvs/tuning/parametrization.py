"""What the tuner varies: the tuned gains, each kept positive (and inside optional bounds) by
a smooth map from an unconstrained parameter.

Tunable gains (:data:`TUNABLE`, read off :data:`jaxvs.studies.axes.GAIN_SHAPES`): the diagonals of
the matrices ``Lambda``, ``K`` (2), ``Gamma``, ``L`` (7), the impedance diagonals ``Mm``,
``Bb``, ``Kk`` (2) and the velocity-filter scalars ``b0``, ``b1`` (size 1); off-diagonal
entries stay as in the scenario. The sizes are those of the scenario the parametrisation is
built from (:func:`parametrize`; :attr:`GainParametrization.sizes`): on a planar n-link arm
(docs/model.md §14) ``K`` has n diagonal entries and ``Gamma``, ``L`` 3n (3 and 9 for the
three-link preset); :data:`TUNABLE` holds the paper's. Each is switched on by naming it,
kept positive by a ``log`` (default) or ``softplus`` map with optional positive bounds, and
may be ``shared`` (one scalar for the whole diagonal). See :class:`GainSpec`.

The velocity filter ``z'' = b0 (s - z) - b1 z'`` must stay inside the fixed-step
integrator's stability region (docs/model.md §8.3). Built from a scenario with the RK4
integrator, ``b0`` and ``b1`` get default upper bounds (:func:`filter_bounds`) that keep both
poles inside it whatever the other one does; the tuner then never leaves the valid region
through them.
"""

from __future__ import annotations

import dataclasses
import math
from typing import Mapping

import jax
import jax.numpy as jnp
import numpy as np

from .._checks import is_finite_number
from ..sim.batch import take
from ..model.controller import Gains
from ..errors import TuningError
from ..studies.axes import DIAGONAL_GAINS, GAIN_SHAPES, MATRIX_GAINS, diagonal, diagonal_size
from ..sim.scenario import Scenario
from ..sim.validation import check_read

# name -> (kind, size): "matrix" gains are tuned on their diagonal, "vector" gains entirely,
# "scalar" gains (the velocity filter's b0, b1) as one value (size 1).
TUNABLE = {name: ("matrix" if name in MATRIX_GAINS else
                  "vector" if name in DIAGONAL_GAINS else "scalar", max(diagonal_size(name), 1))
           for name in GAIN_SHAPES}
TRANSFORMS = ("log", "softplus")
# The radius of the largest half-disc {|z| <= R, Re z <= 0} inside the classical RK4
# stability region |1 + z + z²/2 + z³/6 + z⁴/24| <= 1 (2.6156, reached at arg z = 0.68 pi;
# on the real axis the region reaches 2.785, on the imaginary axis 2.828).
RK4_HALF_DISC = 2.61


def filter_bounds(step: float, integrator: str = "rk4"):
    """Default ``{"b0": (None, hi0), "b1": (None, hi1)}`` upper bounds that keep the
    velocity filter's poles (roots of ``s² + b1 s + b0``) inside the stability region of a
    fixed ``step`` (s) of ``integrator``: ``b0 < (R / step)²`` and ``b1 < R / step`` with
    ``R`` = :data:`RK4_HALF_DISC`. Complex poles have modulus ``sqrt(b0)``, the faster real
    pole is at most ``b1``, so both lie in the half-disc of radius ``R / step``. ``{}`` for
    other integrators (explicit Euler's region holds no half-disc about the origin; there
    an unstable filter is flagged and masked by the objective)."""
    if integrator != "rk4":
        return {}
    r = RK4_HALF_DISC / float(step)
    return {"b0": (None, r * r), "b1": (None, r)}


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
            if b is not None and not (is_finite_number(b) and b > 0):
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


@dataclasses.dataclass(frozen=True)
class GainParametrization:
    """Maps unconstrained parameters ``{name: u (k,)}`` (``k`` = 1 if shared, else the
    diagonal size) to :class:`~jaxvs.Gains` and back. ``init`` holds the parameters of the
    starting gains (those of the scenario(s) the parametrisation was built from); ``sizes``
    ``((name, diagonal size), ...)`` the tuned gains' sizes in that scenario (a three-link
    arm's ``K`` has 3; empty: the paper's, :data:`TUNABLE`)."""

    specs: tuple
    init: dict = dataclasses.field(compare=False)  # hash/eq by specs: a static jit argument
    sizes: tuple = ()  # part of hash/eq: the same specs on another arm are another program

    def size_of(self, name) -> int:
        """Diagonal entries of the tuned gain ``name`` (1 for ``b0``, ``b1``)."""
        return dict(self.sizes).get(name, TUNABLE[name][1])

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
            out[s.name] = jnp.broadcast_to(v, (self.size_of(s.name),))
        return out

    def apply(self, params, gains: Gains) -> Gains:
        """``gains`` (unbatched) with the tuned diagonals replaced; other entries kept."""
        changes = {}
        for name, v in self.values(params).items():
            g = jnp.asarray(getattr(gains, name))
            v = v.astype(g.dtype)
            kind = TUNABLE[name][0]
            if kind == "matrix":
                g = g - jnp.diag(jnp.diag(g)) + jnp.diag(v)
            elif kind == "scalar":
                g = v[0]
            else:
                g = v
            changes[name] = g
        return gains.replace(**changes)

    def params_from_values(self, values: Mapping[str, object], dtype=np.float64):
        """Unconstrained parameters for ``{name: value (scalar or (n,))}`` (NumPy)."""
        out = {}
        for s in self.specs:
            v = np.asarray(values[s.name], np.float64)
            v = v.reshape(-1)[:1] if s.shared else np.broadcast_to(v, (self.size_of(s.name),))
            out[s.name] = jnp.asarray(s.inverse(v), dtype)
        return out

    def gains_dict(self, params):
        """JSON-able ``{name: [diagonal values]}`` of ``params``."""
        return {k: np.asarray(v, np.float64).tolist() for k, v in self.values(params).items()}


def parametrize(tune, base: Gains | Scenario | None = None, *, transform: str = "log",
                bounds: Mapping[str, tuple] | None = None, shared: bool = False,
                dtype=np.float32) -> GainParametrization:
    """Build the parametrisation of the gains to tune.

    ``tune``: ``"Lambda,K"``, ``"b0,b1,Lambda,K,Mm,Bb,Kk"``, a sequence of names and/or
    :class:`GainSpec`, or a mapping ``{name: GainSpec kwargs}``. ``base``: the starting gains
    (a :class:`~jaxvs.Gains`, or a scenario, possibly batched, whose first run's gains are
    used; default the paper's); the tuned diagonals have its sizes (``K`` 3 entries on a
    three-link arm, docs/model.md §14). ``transform``, ``bounds`` (``{name: (lower, upper)}``,
    either may be None) and ``shared`` apply to the names given as strings. ``b0``/``b1``
    given as strings get :func:`filter_bounds` on each side their ``bounds`` leave open,
    for the scenario's step
    (``max(dt, control_period)``, the paper's 1 ms for a :class:`~jaxvs.Gains` base) when
    the filters are integrated by RK4 (the integrator; with a digital controller its update
    form, docs/model.md §11: none for ``"euler"``). Raises :class:`TuningError` naming the
    field.
    """
    if isinstance(tune, str):
        tune = [t.strip() for t in tune.split(",") if t.strip()]
    if isinstance(tune, Mapping):
        tune = [GainSpec(name=k, **dict(v or {})) for k, v in tune.items()]
    bounds = dict(bounds or {})
    step, integrator = 1e-3, "rk4"
    if isinstance(base, Scenario):  # the filters' step and method (docs/model.md §8.3, §11)
        step, integrator = max(base.dt, base.control_period), base.integrator
        if base.control_period and base.control_update == "euler":
            integrator = "euler"
    stable = filter_bounds(step, integrator)
    specs = []
    for t in tune:
        if isinstance(t, GainSpec):
            spec = t
        elif isinstance(t, str):
            lo, hi = bounds.pop(t, (None, None))
            dlo, dhi = stable.get(t, (None, None))  # a side left open keeps the stable bound
            lo, hi = (dlo if lo is None else lo), (dhi if hi is None else hi)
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
        check_read(base, names, "tuned gain", TuningError)
        base = base.gains
        if np.ndim(base.Mm) == 2:  # batched scenario: start from the first run's gains
            base = take(base, 0)
    init, sizes = {}, []
    for s in specs:
        d = np.atleast_1d(diagonal(base, s.name))
        sizes.append((s.name, int(d.size)))
        if s.shared:
            if not np.allclose(d, d[0], rtol=1e-12, atol=0):
                raise TuningError(f"{s.name}: shared=True needs a uniform diagonal, got "
                                  f"{d.tolist()}")
            d = d[:1]
        init[s.name] = jnp.asarray(s.inverse(d), dtype)
    return GainParametrization(tuple(specs), init, tuple(sizes))
