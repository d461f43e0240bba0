"""What the tuner varies: the tuned gains, each kept positive (and inside optional bounds) by
a smooth map from an unconstrained parameter.

Tunable gains (:func:`tunable_gains`, :func:`jaxvs.sim.fields.tunable`): every leaf of the
scenario's control law (``controller.*``) or of the filters' gains (``gains.*``) that is a
scalar, a vector or a square matrix, by its dotted name (a user law's ``controller.Kd``) or
its short name (:data:`TUNABLE`, the paper's: ``Lambda``, ``K`` (2), ``Gamma``, ``L`` (7) on
their diagonals, eq. 15 and 18; the impedance diagonals ``Mm``, ``Bb``, ``Kk`` (2), eq. 10;
the velocity-filter scalars ``b0``, ``b1`` (size 1), eq. 13). A matrix is tuned on its
diagonal (off-diagonal entries stay as in the scenario), a vector entry by entry, a scalar
as one value. The sizes are those of the scenario the parametrisation is built from
(:func:`parametrize`; :attr:`GainParametrization.sizes`): on a planar n-link arm
(docs/model.md §14) ``K`` has n diagonal entries and ``Gamma``, ``L`` 3n (3 and 9 for the
three-link preset). Each is switched on by naming it, kept positive by a ``log`` (default)
or ``softplus`` map with optional positive bounds, and may be ``shared`` (one scalar for the
whole diagonal). See :class:`GainSpec`.

A gain set (:meth:`GainParametrization.gain_set`, :func:`recorded_gains`) is a mapping
``{dotted name: value}`` of whole leaves (one run's shapes); it is what
:func:`~jaxvs.tuning.evaluate` takes besides parameters, and what the JSON files hold under
the names the user gave (:func:`display`).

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
from ..sim import fields
from ..sim.scenario import Scenario
from ..sim.validation import check_read


def _kind(addr) -> str:
    return "matrix" if addr.diagonal else ("vector" if addr.shape else "scalar")


# name -> (kind, size) of the paper's gains by their short names: "matrix" gains are tuned on
# their diagonal, "vector" gains entirely, "scalar" gains (the velocity filter's b0, b1) as
# one value (size 1).
TUNABLE = {g: (_kind(a), max(a.size, 1)) for g in fields.GAIN_NAMES
           for a in [fields.tunable(None)[fields.canonical(g)]]}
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

    ``name``: a tunable gain (:func:`tunable_gains`: a short name of :data:`TUNABLE` or a
    leaf's dotted name, ``"controller.Kd"``). ``transform``: ``"log"`` (value = exp(u); natural for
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

    def check(self, base=None):
        """``self``, checked (the name against the scenario ``base``, the paper's without);
        raises :class:`TuningError`."""
        gain_address(self.name, base)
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


def tunable_gains(base=None) -> dict:
    """``{dotted name: Address}`` of the gains of the scenario ``base`` (the paper's without)
    the tuner may vary (:func:`jaxvs.sim.fields.tunable`)."""
    return fields.tunable(base)


def gain_address(name, base=None) -> fields.Address:
    """The :class:`~jaxvs.sim.fields.Address` of the tunable gain ``name`` in ``base`` (the
    paper's without); a name ``base`` does not have (or with an index, or a leaf that is not
    a scalar, a vector or a square matrix) is a :class:`TuningError` listing the tunable
    names."""
    table = tunable_gains(base)
    try:
        field, entry = fields.split(name)
    except ValueError:
        field, entry = None, None
    if field in table and entry is None:
        return table[field]
    whole = " (a gain is tuned whole: a matrix on its diagonal)" if entry is not None else ""
    raise TuningError(f"unknown gain name {name!r}{whole}; tunable gains are "
                      f"{_tunable_text(base)}")


def _tunable_text(base):
    """``"Lambda, K, ..., b1, or a leaf of the control law AdaptiveLaw by its dotted name
    (controller.Lambda, ...)"``: the tunable names of ``base``."""
    table = tunable_gains(base)
    short = [g for g in fields.GAIN_NAMES if fields.canonical(g) in table]
    law = [k for k in table if k.startswith(fields.LAW)]
    return (f"{', '.join(short)}, or a leaf of the control law {fields.law_name(base)} by its "
            f"dotted name ({', '.join(law) or 'none'})")


def recorded_gains(sc, names=()) -> dict:
    """The gain set ``{dotted name: value (float64 NumPy, one run's shape)}`` of the scenario
    ``sc`` (unbatched) that a tuning run records: every gain with a short name that ``sc``
    has (the paper's ``Lambda, K, Gamma, L, Mm, Bb, Kk, b0, b1``; a user law without ``K``:
    the filters') and the leaves ``names``."""
    table = fields.shapes(sc)
    keys = [fields.canonical(g) for g in fields.GAIN_NAMES if fields.canonical(g) in table]
    keys += [k for k in map(fields.canonical, names) if k not in keys]
    return {k: np.asarray(fields.get(sc, k), np.float64) for k in keys}


def display(gain_set: Mapping, names=()) -> dict:
    """``gain_set`` keyed by the names the user gave: ``names`` (the tuned gains' names as
    given, ``"controller.Kd"``, ``"K"``) for their leaves, the short name (``"b0"``) or the
    dotted name for the others."""
    given = {fields.canonical(k): k for k in names}
    return {given.get(fields.canonical(k), fields.short_name(fields.canonical(k))): v
            for k, v in gain_set.items()}


@dataclasses.dataclass(frozen=True)
class GainParametrization:
    """Maps unconstrained parameters ``{name: u (k,)}`` (``k`` = 1 if shared, else the
    diagonal size; ``name`` as given: ``"K"``, ``"controller.Kd"``) to a scenario's gains and
    back. ``init`` holds the parameters of the starting gains (those of the scenario(s) the
    parametrisation was built from); ``sizes`` ``((name, diagonal size), ...)`` the tuned
    gains' sizes in that scenario (a three-link arm's ``K`` has 3; empty: the paper's,
    :data:`TUNABLE`)."""

    specs: tuple
    init: dict = dataclasses.field(compare=False)  # hash/eq by specs: a static jit argument
    sizes: tuple = ()  # part of hash/eq: the same specs on another arm are another program

    def size_of(self, name) -> int:
        """Diagonal entries of the tuned gain ``name`` (1 for ``b0``, ``b1``)."""
        sizes = dict(self.sizes)
        if name in sizes:
            return sizes[name]
        if name in TUNABLE:
            return TUNABLE[name][1]
        raise TuningError(f"{name!r} is not a gain of this parametrisation ({self.names})")

    @property
    def names(self):
        """The tuned gains' names as given."""
        return tuple(s.name for s in self.specs)

    @property
    def fields(self):
        """The tuned gains' dotted names (:func:`jaxvs.sim.fields.canonical`)."""
        return tuple(fields.canonical(s.name) for s in self.specs)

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

    def apply(self, params, sc):
        """The scenario ``sc`` (one run, unbatched: inside ``vmap``) with the tuned
        diagonals replaced, other entries kept (a matrix gain off its diagonal, every other
        leaf). ``sc`` may also be a :class:`~jaxvs.Gains` when only the filters' gains are
        tuned."""
        for name, v in self.values(params).items():
            g = jnp.asarray(fields.get_value(sc, name))
            v = v.astype(g.dtype)
            if g.ndim == 2:  # a matrix gain: its diagonal
                g = g - jnp.diag(jnp.diag(g)) + jnp.diag(v)
            elif g.ndim == 0:
                g = v[0]
            else:
                g = v
            sc = fields.set_value(sc, name, g)
        return sc

    def masked(self, tuned, sc, ok):
        """``tuned`` (:meth:`apply` of ``sc``) where ``ok``, else ``sc``'s own values of the
        tuned leaves with their gradient stopped (the masking of
        :mod:`jaxvs.tuning.objective`)."""
        for name in self.names:
            new = jnp.where(ok, fields.get_value(tuned, name),
                            jax.lax.stop_gradient(fields.get_value(sc, name)))
            tuned = fields.set_value(tuned, name, new)
        return tuned

    def gain_set(self, params, base) -> dict:
        """The gain set ``{dotted name: value}`` (float64 NumPy) of the scenario ``base``
        (unbatched) with the tuned diagonals of ``params`` (:func:`recorded_gains`: the
        gains with a short name and the tuned leaves)."""
        return recorded_gains(self.apply(params, base), self.names)

    def params_from_values(self, values: Mapping[str, object], dtype=np.float64):
        """Unconstrained parameters for ``{name: value (scalar or (n,))}`` (NumPy; a name
        as given or its dotted name)."""
        out = {}
        for s in self.specs:
            key = s.name if s.name in values else fields.canonical(s.name)
            v = np.asarray(values[key], np.float64)
            v = v.reshape(-1)[:1] if s.shared else np.broadcast_to(v, (self.size_of(s.name),))
            out[s.name] = jnp.asarray(s.inverse(v), dtype)
        return out

    def gains_dict(self, params):
        """JSON-able ``{name: [diagonal values]}`` of ``params`` (names as given)."""
        return {k: np.asarray(v, np.float64).tolist() for k, v in self.values(params).items()}


def parametrize(tune, base: Scenario | Gains | None = None, *, transform: str = "log",
                bounds: Mapping[str, tuple] | None = None, shared: bool = False,
                dtype=np.float32) -> GainParametrization:
    """Build the parametrisation of the gains to tune.

    ``tune``: ``"Lambda,K"``, ``"b0,b1,Lambda,K,Mm,Bb,Kk"``, ``"controller.Kd,controller.Kp"``
    (a law's own leaves), a sequence of names and/or :class:`GainSpec`, or a mapping ``{name:
    GainSpec kwargs}``. ``base``: the starting gains, a scenario (possibly batched: its first
    run), default the paper's (a :class:`~jaxvs.Gains`: the paper's scenario with those
    filters' gains); the names are those it has (:func:`tunable_gains`; a name it lacks is
    refused, listing its law's tunable leaves) and the tuned diagonals have its sizes (``K`` 3
    entries on a three-link arm, docs/model.md §14). ``transform``, ``bounds`` (``{name:
    (lower, upper)}``, either may be None) and ``shared`` apply to the names given as strings.
    ``b0``/``b1`` given as strings get :func:`filter_bounds` on each side their ``bounds``
    leave open, for the scenario's step (``max(dt, control_period)``) when the filters are
    integrated by RK4 (the integrator; with a digital controller its update form,
    docs/model.md §11: none for ``"euler"``). Raises :class:`TuningError` naming the field.
    """
    if isinstance(tune, str):
        tune = [t.strip() for t in tune.split(",") if t.strip()]
    if isinstance(tune, Mapping):
        tune = [GainSpec(name=k, **dict(v or {})) for k, v in tune.items()]
    given = isinstance(base, Scenario)  # (a Gains base is the paper's scenario: not checked)
    if base is None:
        base = Scenario()
    elif isinstance(base, Gains):
        base = Scenario(gains=base)
    elif not isinstance(base, Scenario):
        raise TuningError(f"base must be a jaxvs.Scenario (the starting gains), got "
                          f"{type(base).__name__}")
    if fields.batch_ndim(base):  # batched scenario: start from the first run's gains
        base = take(base, 0)
    bounds = {fields.canonical(k): (k, v) for k, v in dict(bounds or {}).items()}
    # the filters' step and method (docs/model.md §8.3, §11)
    step, integrator = max(base.dt, base.control_period), base.integrator
    if base.control_period and base.control_update == "euler":
        integrator = "euler"
    stable = {fields.canonical(k): v for k, v in filter_bounds(step, integrator).items()}
    specs = []
    for t in tune:
        if isinstance(t, GainSpec):
            spec = t
        elif isinstance(t, str):
            key = fields.canonical(t)
            lo, hi = bounds.pop(key, (None, (None, None)))[1]
            dlo, dhi = stable.get(key, (None, None))  # a side left open keeps the stable bound
            lo, hi = (dlo if lo is None else lo), (dhi if hi is None else hi)
            spec = GainSpec(t, transform=transform, lower=lo, upper=hi, shared=shared)
        else:
            raise TuningError(f"tune entries must be gain names or GainSpec, got {t!r}")
        specs.append(spec.check(base))
    if not specs:
        raise TuningError(f"tune must name at least one gain of {_tunable_text(base)}")
    names = [s.name for s in specs]
    if len({fields.canonical(k) for k in names}) != len(names):
        raise TuningError(f"tune names a gain twice: {names}")
    if bounds:
        raise TuningError(f"bounds given for gains that are not tuned: "
                          f"{sorted(k for k, _ in bounds.values())}")
    if given:
        check_read(base, names, "tuned gain", TuningError)
    init, sizes = {}, []
    for s in specs:
        d = np.atleast_1d(fields.diagonal(base, s.name))
        sizes.append((s.name, int(d.size)))
        if s.shared:
            if not np.allclose(d, d[0], rtol=1e-12, atol=0):
                raise TuningError(f"{s.name}: shared=True needs a uniform diagonal, got "
                                  f"{d.tolist()}")
            d = d[:1]
        init[s.name] = jnp.asarray(s.inverse(d), dtype)
    return GainParametrization(tuple(specs), init, tuple(sizes))
