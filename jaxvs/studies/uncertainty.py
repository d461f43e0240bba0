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
shape.

Names are read by :mod:`jaxvs.sim.fields`: a dotted name, its older names and the gains'
short names alike (``theta_hat0``, ``gains.K`` and ``K`` are the paper's law's
``controller.theta_hat0``, ``controller.K``); the control law's leaves under ``controller.``,
a user law's own gains too (``"controller.Kd": Uniform(10)``). A model is built before it
meets its base, so a ``controller.*`` name is checked against the base's law then
(:meth:`UncertaintyModel.check_shapes`). A run's draws are keyed by the name as given
(below), so ``"theta_hat0"`` keeps the draws it had.

The shapes are those of the base scenario (:func:`jaxvs.sim.scenario.field_shapes`), so the
same model form serves the paper's :class:`~jaxvs.Plant` and a planar n-link arm
(:class:`~jaxvs.PlanarArm`, docs/model.md §14), whose plant fields are ``plant.l``,
``plant.m``, ``plant.lc``, ``plant.I`` (n,) and whose ``q0`` (n,), ``theta_hat0`` (3n,),
``controller.K`` (n, n) follow n. A name may address one entry of a vector field,
``"plant.m[2]"`` (the mass of link 3 alone: a scalar distribution; the other entries keep the
base's values), or one diagonal entry of a matrix gain (a square leaf of the law),
``"K[1]"``; ``"plant.m"`` samples every entry, independently. A field and one of its entries,
one leaf under two of its names, a field the base does not have (``"plant.m1"`` on an arm,
``"controller.Kd"`` on the paper's law) or an index out of range is refused, naming the field
and its valid range (:meth:`UncertaintyModel.check_shapes`, before anything is sampled).

``camera.*`` is the *true* camera; the controller's ``camera_model`` stays nominal, so
sampling it is a calibration error (docs/model.md §3). Sampling ``plant.*`` changes the true plant
only; ``theta_hat0`` is the controller's prior and is sampled on its own (docs/model.md §7).

Keyed sampling: the draw for run ``i`` and field ``name`` comes from
``fold_in(fold_in(key, i), crc32(name))``, so a run's sample does not depend on the batch,
the chunk, the device count, or which other fields are sampled. The standard draws
(``U[-1, 1]``, ``N(0, 1)``) are float32 whatever ``jax_enable_x64`` says; the transform to
field values is float64 NumPy.

Starts outside the r-zone: with ``start_margin`` set, a run whose start end effector lies
closer than ``obstacle.r + start_margin`` to the obstacle surface (computed from that run's
sampled plant, obstacle and ``q0``, :func:`jaxvs.model.workspace.start_clearance`) draws ``q0``
again, attempt ``a = 1, 2, …`` from ``fold_in(k, a)`` where ``k`` is the run's ``q0`` key
(attempt 0), until it starts outside; the first accepted attempt is kept. So ``q0`` follows
its distribution conditioned on the start lying outside the zone, the runs that started
outside anyway keep their draw, and the result is still a pure function of the run index.

Space-filling designs: ``UncertaintyModel(dists, design="lhs" | "sobol", n_design=N)``
replaces the independent draws by a Latin hypercube (``scipy.stats.qmc.LatinHypercube``) or a
scrambled Sobol' sequence (``scipy.stats.qmc.Sobol(scramble=True)``) of ``N`` points in the
unit hypercube, one dimension per scalar component of every sampled (non-``Fixed``) field, in
the order of :meth:`UncertaintyModel.dimensions` (fields sorted by name, components in C
order). The design of the whole study is generated once from the key (its key data seed a
``numpy.random.SeedSequence``; an integer seed ``s`` is ``PRNGKey(s)``) and run ``i`` takes row
``i``, so a run's sample again does not depend on the batch, the chunk or the device count
(but, unlike random sampling, on ``N`` and on which fields are sampled). A row's uniforms ``u``
are mapped through each distribution by :meth:`UncertaintyModel.from_unit`: uniform
distributions take ``2u - 1``, normal and log-normal ones the inverse normal CDF
``scipy.special.ndtri(u)`` (``u`` clipped to ``[2**-53, 1 - 2**-53]``), then the transforms
above, in float64. Starts inside the zone redraw ``q0`` by the keyed random redraws above, so
the few redrawn runs leave the design. The default ``design="random"`` is the keyed sampling
above, unchanged.
"""

from __future__ import annotations

import dataclasses
import functools
import math
import zlib
from typing import Mapping

import jax
import jax.numpy as jnp
import numpy as np

from .._checks import is_finite_number, is_integer
from .._io import _jsonable
from ..sim.batch import broadcast, validate_batch  # noqa: F401 (validate_batch re-exported)
from ..errors import UncertaintyError
from ..sim.scenario import Scenario, _field_values
from ..model.impedance import Wall
from ..model.planar.params import PlanarArm
from ..model.target import LinePath
from ..model.workspace import start_clearance
from ..sim.validation import check_read
from .distributions import (DISTRIBUTIONS, Fixed, LogNormal, Normal,  # noqa: F401
                            Uniform, _arr)
from ..sim import fields
from .axes import (get_field, get_value, plant_hint,  # noqa: F401 (re-exported)
                   scenario_shapes, set_field, set_value)

# The documented quantities; any other array leaf of Scenario may be sampled as well.
COMMON_FIELDS = ("plant.m1", "plant.m2", "plant.lc1", "plant.lc2", "plant.I1", "plant.I2",
                 "plant.payload", "theta_hat0", "q0", "path.center", "path.radius",
                 "path.omega", "obstacle.center", "camera.depth", "camera.scale")


ARM_FIELDS = ("plant.l", "plant.m", "plant.lc", "plant.I")  # (n,) each on a planar arm

DESIGNS = ("random", "lhs", "sobol")

MAX_START_ATTEMPTS = 256  # q0 draws per run before a start outside the zone is given up
_ATTEMPT_BLOCK = 32       # q0 redraws drawn at once for every run of a batch


def field_names(sc: Scenario):
    """Dotted names of every array leaf of a scenario (``"plant.m1"``, ``"q0"``, …)."""
    return [name for name, _ in _field_values(sc)]


# Field names a model may sample: those of the paper's scenario, of a planar arm's and of the
# shipped path and obstacle kinds (a line path, a wall), and any leaf of a control law
# (controller.*: checked against the base's law, check_shapes).
KNOWN_FIELDS = frozenset(field_names(Scenario())) | frozenset(
    field_names(Scenario(plant=PlanarArm(), path=LinePath(), obstacle=Wall())))


def _split(name):
    """``(canonical field, entry)`` of a model's name (:func:`jaxvs.sim.fields.split`)."""
    try:
        return fields.split(name)
    except ValueError as exc:
        raise UncertaintyError(f"uncertainty model: {exc}") from None


def _seed_key(key):
    """A typed-or-raw PRNG key from a key or an integer seed."""
    if isinstance(key, (int, np.integer)):
        return jax.random.PRNGKey(int(key))
    return key


@dataclasses.dataclass(frozen=True)
class UncertaintyModel:
    """Distributions over scenario fields: ``{dotted name: Uniform | Normal | LogNormal |
    Fixed}``. Checked on construction (unknown names, negative spreads, bad bounds).

    ``start_margin`` (m, optional): keep every start outside the obstacle's r-zone by at
    least this much, redrawing ``q0`` (module docstring); needs a random ``q0``
    distribution.

    ``design``: ``"random"`` (independent keyed draws, the default), ``"lhs"`` (Latin
    hypercube) or ``"sobol"`` (scrambled Sobol'); the last two need ``n_design``, the number
    of runs of the study (run indices must lie below it; module docstring).
    """

    dists: Mapping[str, object]
    start_margin: float | None = None
    design: str = "random"
    n_design: int | None = None

    def __post_init__(self):
        if not isinstance(self.dists, Mapping):
            raise UncertaintyError(f"dists must be a mapping {{dotted field name: "
                                   f"distribution}}, e.g. {{'plant.m1': Uniform(20)}}, got "
                                   f"{type(self.dists).__name__} {self.dists!r:.80}")
        seen = {}  # canonical field -> [(name, entry)]
        for name, d in self.dists.items():
            if not isinstance(name, str):
                raise UncertaintyError(f"the uncertainty model's field names must be dotted "
                                       f"names (str) such as 'plant.m1', got {name!r}")
            field, entry = _split(name)
            if field not in KNOWN_FIELDS and not field.startswith(fields.LAW):
                raise UncertaintyError(
                    f"unknown scenario field {name!r} in the uncertainty model; valid names "
                    f"include {', '.join(COMMON_FIELDS)} (any array leaf of Scenario); on a "
                    f"planar arm (jaxvs.PlanarArm) {', '.join(ARM_FIELDS)}, and one entry of a "
                    f"vector field as e.g. 'plant.m[2]'; a leaf of the control law as "
                    f"'controller.NAME' (e.g. 'controller.K[1]')")
            same = seen.setdefault(field, [])
            for other, e in same:
                if e == entry:
                    what = field if entry is None else f"{field}[{entry}]"
                    raise UncertaintyError(f"the uncertainty model samples {what} twice: "
                                           f"{other!r} and {name!r}")
                if e is None or entry is None:
                    whole, part = (name, other) if entry is None else (other, name)
                    also = "" if whole == field else f" (both {field})"
                    raise UncertaintyError(
                        f"the uncertainty model samples {whole} and its entry {part!r}{also}:"
                        f" give the whole field or its entries")
            same.append((name, entry))
            if not isinstance(d, DISTRIBUTIONS):
                raise UncertaintyError(f"{name}: expected one of Uniform, Normal, LogNormal, "
                                       f"Fixed, got {d!r}")
            d.check(name)
        m = self.start_margin
        if m is not None:
            if not is_finite_number(m) or m < 0:
                raise UncertaintyError(f"start_margin must be a finite number >= 0 (m) or "
                                       f"None, got {m!r}")
            if not isinstance(self.dists.get("q0"), (Uniform, Normal, LogNormal)):
                raise UncertaintyError("start_margin redraws q0: the model needs a random q0 "
                                       "distribution (Uniform, Normal or LogNormal)")
        if self.design not in DESIGNS:
            raise UncertaintyError(f"design must be one of {DESIGNS}, got {self.design!r}")
        nd = self.n_design
        if self.design == "random":
            if nd is not None:
                raise UncertaintyError("n_design is for design='lhs' or 'sobol' (random "
                                       "sampling needs no study size)")
        elif not is_integer(nd) or not 1 <= nd < 2**31:
            raise UncertaintyError(f"design={self.design!r} needs n_design, the number of runs "
                                   f"of the study (an integer in [1, 2**31)), got {nd!r}")

    def shape(self, name, base=None):
        """The one-run shape of what ``name`` samples in the scenario ``base`` (``()`` for an
        entry ``"plant.m[2]"``); without ``base`` the paper's table, for its fields only."""
        field, entry = _split(name)
        if entry is not None:
            return ()
        shapes = scenario_shapes(base)
        if field not in shapes:
            raise UncertaintyError(f"{name}: not a field of the paper's scenario; its shape "
                                   f"is that of the base scenario: give base (e.g. "
                                   f"dimensions(base))")
        return tuple(shapes[field])

    def dimensions(self, base=None):
        """``[(name, component index)]``, one entry per dimension of a design: every scalar
        component of every sampled (non-``Fixed``) field, fields sorted by name, components
        in C order (``index`` is a tuple, ``()`` for a scalar field or one entry such as
        ``"plant.m[2]"``). Shapes of the scenario ``base`` (the paper's without)."""
        out = []
        for name in sorted(k for k, d in self.dists.items() if not isinstance(d, Fixed)):
            out.extend((name, ix) for ix in np.ndindex(*self.shape(name, base)))
        return out

    def dimension_labels(self, base=None):
        """Names of the dimensions: ``"plant.m1"``, ``"q0[0]"``, ``"K[0,1]"``; on a
        planar arm ``"plant.m[2]"`` (the field's entry, or the entry sampled alone)."""
        return [name + (f"[{','.join(map(str, ix))}]" if ix else "")
                for name, ix in self.dimensions(base)]

    def targets(self, base=None) -> dict:
        """``{(field, entry): name}``: the entries each sampled name sets (as
        :func:`jaxvs.studies.axes.axis_targets` counts them: a vector's entries, a matrix
        gain's diagonal, ``(field, None)`` for a scalar), fields and sizes of ``base``."""
        shapes = scenario_shapes(base)
        out = {}
        for name in self.dists:
            field, entry = _split(name)
            addr = fields.Address(name, field, entry, tuple(shapes.get(field, ())))
            out.update({t: name for t in addr.targets()})
        return out

    def from_unit(self, base: Scenario, u, key=None) -> Scenario:
        """Scenarios from points ``u`` (n, D) of the unit hypercube (columns in the order of
        :meth:`dimensions`): each column is mapped through its distribution (uniform: ``2u -
        1``; normal, log-normal: ``ndtri(u)``; then the transform). ``Fixed`` fields are set,
        unsampled leaves are copies of ``base``. NumPy leaves with a leading axis ``n``.

        Start conditioning only with ``key`` (and the model's ``start_margin``): a point whose
        start lies too near the obstacle redraws ``q0`` as :meth:`sample` does, the redraws
        keyed by ``key`` and a 31-bit hash of the point's own ``q0`` uniforms (instead of a
        run index), so the scenario is a deterministic function of the point: points with the
        same ``q0`` uniforms and the same other values give the same run."""
        self.check_shapes(base)
        u = np.asarray(u, np.float64)
        dims = self.dimensions(base)
        if u.ndim != 2 or u.shape[1] != len(dims):
            raise UncertaintyError(f"unit-hypercube points must have shape (n, {len(dims)}) "
                                   f"(one column per dimension), got {u.shape}")
        if not np.all((u >= 0) & (u <= 1)):
            raise UncertaintyError("unit-hypercube points must lie in [0, 1]")
        n = u.shape[0]
        batch = broadcast(base, n)
        col = 0
        for k in sorted(self.dists):
            d, shape = self.dists[k], np.shape(get_value(base, k))
            if isinstance(d, Fixed):
                v = np.broadcast_to(np.asarray(d.value, np.float64), (n, *shape)).copy()
            else:
                size = int(np.prod(shape, dtype=np.int64))
                std = _unit_to_standard(u[:, col:col + size].reshape(n, *shape), d.standard)
                col += size
                v = d.transform(std, np.asarray(get_value(base, k), np.float64))
            batch = set_value(batch, k, v)
        if key is not None and self.start_margin is not None:
            cols = [j for j, (name, _) in enumerate(dims) if name == "q0"]
            ids = np.array([zlib.crc32(np.ascontiguousarray(r).tobytes()) & 0x7FFFFFFF
                            for r in u[:, cols]], np.int64)
            batch = self._start_outside_zone(batch, base, _seed_key(key), ids)
        return batch

    def design_points(self, key, indices=None, base=None):
        """Rows ``indices`` (default: all) of the design (``(n_design, D)`` points of the
        unit hypercube) generated from ``key`` (a PRNG key or an integer seed); ``"lhs"`` or
        ``"sobol"`` only; ``D`` counts the dimensions in the shapes of ``base`` (the paper's
        without)."""
        if self.design == "random":
            raise UncertaintyError("design='random' has no design matrix (keyed draws)")
        pts = _design(self.design, int(self.n_design), len(self.dimensions(base)),
                      _key_entropy(_seed_key(key)))
        return pts if indices is None else pts[np.asarray(indices, np.int64)]

    def check_shapes(self, base: Scenario):
        """Raise if a name is not a field of ``base`` (a plant field of the other plant
        kind: ``"plant.m1"`` on a planar arm, ``"plant.m"`` on the paper's plant), indexes a
        scalar or a field out of range (``"plant.m[3]"`` on three links), or if a
        distribution's parameters do not broadcast to the shape of what it samples."""
        shapes = scenario_shapes(base)
        for name in self.dists:
            field, _ = _split(name)
            if field not in shapes:
                law = (f"; the control law {fields.law_name(base)} has no leaf "
                       f"{field[len(fields.LAW):]} (its leaves: "
                       f"{', '.join(fields.law_leaves(base)) or 'none'})"
                       if field.startswith(fields.LAW) else "")
                raise UncertaintyError(
                    f"{name}: not a field of this scenario (the uncertainty model samples "
                    f"{name!r})" + (law or plant_hint(field, base) or fields.kind_hint(field, base)
                                    or "; a pattern's fields need a scenario with a pattern"))
            try:
                fields.resolve(name, base, error=UncertaintyError)
            except UncertaintyError as exc:
                raise UncertaintyError(f"{name}: {exc}") from None
        check_read(base, list(self.dists), "uncertainty model field", UncertaintyError)
        for name, d in self.dists.items():
            shape = np.shape(get_value(base, name))
            for f in dataclasses.fields(d):
                p = getattr(d, f.name)
                if p is None:
                    continue
                try:
                    fits = np.broadcast_shapes(np.shape(p), shape) == shape
                except ValueError:  # not broadcastable at all
                    fits = False
                if not fits:
                    raise UncertaintyError(f"{name}: {type(d).__name__} {f.name} of shape "
                                           f"{np.shape(p)} does not fit the field shape {shape}"
                                           f" (a scalar, or an array that broadcasts to it)")

    def sample(self, base: Scenario, key, indices) -> Scenario:
        """Scenarios for runs ``indices`` (int array (n,)): every array leaf gets a leading
        axis ``n`` (NumPy arrays; unsampled leaves are copies of ``base``). Run ``i`` draws
        from ``fold_in(key, i)``; ``key`` may be an integer seed."""
        self.check_shapes(base)
        indices = np.asarray(indices, dtype=np.int64).reshape(-1)
        if indices.size and (indices.min() < 0 or indices.max() >= 2**31):
            raise UncertaintyError("run indices must lie in [0, 2**31)")
        n = indices.size
        if self.design != "random" and indices.size and indices.max() >= self.n_design:
            raise UncertaintyError(f"run index {int(indices.max())} is outside the design of "
                                   f"n_design={self.n_design} runs")
        batch = broadcast(base, n)
        if not self.dists or n == 0:
            return batch
        key = _seed_key(key)
        if self.design != "random":
            batch = self.from_unit(base, self.design_points(key, indices, base))
            if self.start_margin is not None:
                batch = self._start_outside_zone(batch, base, key, indices)
            return batch
        names = sorted(k for k, d in self.dists.items() if not isinstance(d, Fixed))
        shapes = {k: np.shape(get_value(base, k)) for k in self.dists}
        std = (_sampler(tuple((k, self.dists[k].standard, shapes[k]) for k in names))(
            key, indices.astype(np.uint32)) if names else {})
        for k, d in self.dists.items():
            if isinstance(d, Fixed):
                v = np.broadcast_to(np.asarray(d.value, np.float64), (n, *shapes[k])).copy()
            else:
                v = d.transform(np.asarray(std[k], np.float64),
                                np.asarray(get_value(base, k), np.float64))
            batch = set_value(batch, k, v)
        if self.start_margin is not None:
            batch = self._start_outside_zone(batch, base, key, indices)
        return batch

    def _start_outside_zone(self, batch, base, key, indices):
        """Redraw ``q0`` of the runs that start too near the obstacle (module docstring)."""
        d = self.dists["q0"]
        limit = np.asarray(batch.obstacle.r, np.float64) + self.start_margin
        bad = start_clearance(batch) < limit
        q0 = np.array(batch.q0)
        nominal = np.asarray(base.q0, np.float64)
        redraw = _redraw_sampler(d.standard, np.shape(nominal), _ATTEMPT_BLOCK)
        first = 1
        while bad.any():
            if first > MAX_START_ATTEMPTS:
                run = int(indices[np.flatnonzero(bad)[0]])
                raise UncertaintyError(
                    f"run {run}: no q0 draw in {MAX_START_ATTEMPTS} attempts starts at least "
                    f"{self.start_margin} m outside the obstacle's r-zone; lower the q0 or "
                    f"obstacle spread or start_margin")
            std = np.asarray(redraw(key, indices.astype(np.uint32), np.uint32(first)),
                             np.float64)                              # (n, attempts, 2)
            cand = d.transform(std, nominal)
            trial = batch.replace(q0=cand.transpose(1, 0, 2))         # (attempts, n, 2)
            ok = (start_clearance(trial) >= limit).T & bad[:, None]   # (n, attempts)
            hit = ok.any(1)
            j = np.argmax(ok, 1)
            rows = np.flatnonzero(hit)
            q0[rows] = cand[rows, j[rows]]
            bad &= ~hit
            first += _ATTEMPT_BLOCK
        return batch.replace(q0=q0)

    def describe(self, base=None):
        """A JSON-able description (for configs and resume checks); a design's dimensions in
        the shapes of ``base`` (the paper's without)."""
        out = {k: {"dist": type(d).__name__, **{f.name: _jsonable(getattr(d, f.name))
                                                for f in dataclasses.fields(d)}}
               for k, d in sorted(self.dists.items())}
        if self.start_margin is not None:
            out["start_outside_zone"] = {"margin_m": float(self.start_margin), "redraws": "q0",
                                         "max_attempts": MAX_START_ATTEMPTS}
        if self.design != "random":
            out["design"] = {"kind": self.design, "n_design": int(self.n_design),
                             "dimensions": self.dimension_labels(base),
                             "generator": ("scipy.stats.qmc.LatinHypercube" if self.design ==
                                           "lhs" else "scipy.stats.qmc.Sobol(scramble=True)")}
        return out


_U_EPS = 2.0**-53  # normal quantiles of design points are taken on [eps, 1 - eps]


def _unit_to_standard(u, kind):
    """Uniforms on [0, 1] to the standard draws of :meth:`UncertaintyModel.sample`."""
    if kind == "uniform":
        return 2.0 * u - 1.0
    from scipy.special import ndtri

    return ndtri(np.clip(u, _U_EPS, 1.0 - _U_EPS))


def _key_entropy(key):
    """The key data of a PRNG key as a tuple of ints (the entropy of a design's generator)."""
    if jax.dtypes.issubdtype(getattr(key, "dtype", None), jax.dtypes.prng_key):
        key = jax.random.key_data(key)
    return tuple(int(v) for v in np.asarray(key, np.uint32).ravel())


def qmc_rng_kwarg(rng):
    """``{"rng": rng}`` or, for SciPy < 1.15, ``{"seed": rng}`` (the keyword of the qmc
    engines and of ``scipy.stats.sobol_indices`` was renamed)."""
    import inspect

    from scipy.stats import qmc

    return {"rng" if "rng" in inspect.signature(qmc.Sobol).parameters else "seed": rng}


@functools.lru_cache(maxsize=8)
def _design(kind, n, d, entropy):
    """The ``(n, d)`` design of a study (cached: built once, whatever the chunking)."""
    from scipy.stats import qmc

    rng = np.random.default_rng(np.random.SeedSequence(entropy))
    if d == 0:
        pts = np.zeros((n, 0))
    elif kind == "lhs":
        pts = qmc.LatinHypercube(d=d, scramble=True, **qmc_rng_kwarg(rng)).random(n)
    else:  # a prefix of the 2**m points: balanced when n is a power of two
        m = max(0, int(math.ceil(math.log2(n))))
        pts = qmc.Sobol(d=d, scramble=True, **qmc_rng_kwarg(rng)).random_base2(m)[:n]
    pts = np.ascontiguousarray(pts, np.float64)
    pts.setflags(write=False)
    return pts


def _crc(name):
    return zlib.crc32(name.encode()) & 0x7FFFFFFF


@functools.lru_cache(maxsize=None)
def _sampler(spec):
    """``(key, indices (n,)) -> {name: (n, *shape)}`` standard float32 draws (``U[-1, 1]`` or
    ``N(0, 1)``) for ``spec = ((name, "uniform" | "normal", shape), ...)``: one jitted vmap
    over run indices, cached per spec. The draws do not depend on ``jax_enable_x64``; the
    transform to field values is done afterwards in float64 NumPy."""
    def one(key, i):
        k_run = jax.random.fold_in(key, i)
        return {name: _standard(jax.random.fold_in(k_run, _crc(name)), kind, shape)
                for name, kind, shape in spec}

    return jax.jit(jax.vmap(one, in_axes=(None, 0)))


def _standard(key, kind, shape):
    return (jax.random.uniform(key, shape, jnp.float32, -1.0, 1.0) if kind == "uniform"
            else jax.random.normal(key, shape, jnp.float32))


@functools.lru_cache(maxsize=None)
def _redraw_sampler(kind, shape, n_attempts):
    """``(key, indices (n,), first) -> (n, n_attempts, *shape)``: the ``q0`` redraws
    ``a = first, …, first + n_attempts - 1`` of each run, from ``fold_in(k_q0, a)``."""
    def one(key, i, first):
        k = jax.random.fold_in(jax.random.fold_in(key, i), _crc("q0"))
        return jax.vmap(lambda a: _standard(jax.random.fold_in(k, a), kind, shape))(
            first + jnp.arange(n_attempts, dtype=jnp.uint32))

    return jax.jit(jax.vmap(one, in_axes=(None, 0, None)))
