"""Gain and field addressing for studies and the tuner: the gain shapes, names such as
``"K[1]"`` or ``"sensor.frame_rate"``, setting them on a batch, and value ranges such as
``"log:2:200:16"``.

:data:`GAIN_SHAPES` is read off the :class:`~jaxvs.Gains` defaults, so a new gain is known
here as soon as it is a field there. ``Lambda``, ``K``, ``Gamma``, ``L`` are matrices (docs/model.md
§6–§7); ``Mm``, ``Bb``, ``Kk`` hold the diagonals of the impedance matrices (§5); ``b0``,
``b1`` are the velocity-filter scalars (§4).

Study axes (:func:`parse_axis_name`) name a gain as above or any other array leaf of a
:class:`~jaxvs.Scenario` by its dotted name (``"sensor.frame_rate"``, ``"sensor.latency"``,
``"actuator.tau_max"`` for both entries or ``"actuator.tau_max[0]"`` for one, ``"plant.m1"``,
``"q0[1]"``).

Shapes come from the scenario given (the study's base, :func:`scenario_shapes`:
:func:`jaxvs.sim.scenario.field_shapes`), so the same names serve the paper's
:class:`~jaxvs.Plant` and a planar n-link arm (:class:`~jaxvs.PlanarArm`, docs/model.md §14):
on the arm ``"plant.m"`` is every link mass, ``"plant.m[2]"`` the mass of link 3,
``"plant.l[0]"``, ``"plant.I[1]"``, ``"q0[2]"`` one entry, ``"K[2]"`` a diagonal entry of the
3 × 3 ``K``, ``"Gamma[8]"`` of the 9 × 9 ``Gamma``. Without a scenario the table is the
paper's (:data:`jaxvs.sim.scenario.FIELD_SHAPES`). An index out of range, an index on a
scalar, or a field the scenario's plant does not have (``"plant.m1"`` on an arm,
``"plant.m"`` on the paper's plant) is a :class:`~jaxvs.errors.StudyError` naming the field
and its valid range.
"""

from __future__ import annotations

import dataclasses
import re

import jax
import numpy as np

from ..model.controller import GAIN_SHAPES, Gains  # noqa: F401 (GAIN_SHAPES: the one table)
from .._checks import RUNS_MAX
from ..errors import StudyError
from ..model.dynamics import Plant
from ..sim.scenario import FIELD_SHAPES, field_shapes, is_arm

MATRIX_GAINS = tuple(k for k, s in GAIN_SHAPES.items() if len(s) == 2)
DIAGONAL_GAINS = tuple(k for k, s in GAIN_SHAPES.items() if len(s) >= 1)


def diagonal_size(name: str) -> int:
    """Number of diagonal entries of gain ``name`` (0 for a scalar)."""
    s = GAIN_SHAPES[name]
    return s[0] if s else 0


_GAIN_RE = re.compile(r"^(?:gains\.)?([A-Za-z]\w*)(?:\[(\d+)\])?$")


def parse_gain_name(name: str, base=None):
    """``"K"`` → ``("K", None)``, ``"Kk[1]"`` → ``("Kk", 1)``; raises :class:`StudyError`.

    Matrices: the value times the identity, or ``X[i]`` one diagonal entry; vectors: every
    entry, or ``X[i]`` one; scalars take no index. The sizes are those of the scenario
    ``base`` (``K[2]`` exists on a three-link arm, docs/model.md §14), the paper's without.
    """
    return _parse_gain(name, _gain_sizes(scenario_shapes(base)))


def _gain_sizes(shapes):
    """``{gain: entries addressable one at a time}`` (0 for a scalar) from one-run shapes."""
    return {g: (shapes[f"gains.{g}"][0] if shapes[f"gains.{g}"] else 0) for g in GAIN_SHAPES}


def _parse_gain(name, sizes):
    m = _GAIN_RE.match(str(name).strip())
    if not m or m.group(1) not in GAIN_SHAPES:
        raise StudyError(f"unknown gain name {name!r}; valid: {', '.join(GAIN_SHAPES)} "
                         f"(matrices/vectors also as e.g. 'K[0]', 'Kk[1]')")
    g, i = m.group(1), m.group(2)
    size = sizes[g]
    if i is not None:
        i = int(i)
        if size == 0:
            raise StudyError(f"gain {g} is a scalar and takes no index, got {name!r}")
        if i >= size:
            raise StudyError(f"index {i} out of range for {g} (size {size}: indices 0 to "
                             f"{size - 1}) in {name!r}")
    return g, i


def targets(name: str, base=None):
    """The ``(gain, entry)`` pairs that ``name`` sets (entry ``None`` for a scalar; sizes of
    the scenario ``base``, the paper's without)."""
    sizes = _gain_sizes(scenario_shapes(base))
    g, i = _parse_gain(name, sizes)
    if i is not None:
        return [(g, i)]
    return [(g, j) for j in range(sizes[g])] or [(g, None)]


def scenario_shapes(base=None) -> dict:
    """``{dotted name: one-run shape}`` of the scenario ``base``
    (:func:`jaxvs.sim.scenario.field_shapes`; a batch of runs gives its runs' shapes), or the
    paper's table :data:`AXIS_SHAPES` when ``base`` is None."""
    return AXIS_SHAPES if base is None else field_shapes(base)


# Study axes: every array leaf of a scenario by its dotted name; gains also by their short name.
AXIS_SHAPES = dict(FIELD_SHAPES)
MATRIX_FIELDS = tuple(f"gains.{g}" for g in MATRIX_GAINS)
_AXIS_RE = re.compile(r"^([A-Za-z_][\w.]*?)(?:\[(\d+)\])?$")


def parse_axis_name(name: str, base=None):
    """The scenario field and entry a study axis sets: ``"K"`` → ``("gains.K", None)``,
    ``"Lambda[1]"`` → ``("gains.Lambda", 1)``, ``"sensor.frame_rate"`` →
    ``("sensor.frame_rate", None)``, ``"actuator.tau_max[0]"`` → ``("actuator.tau_max", 0)``,
    on a planar arm ``"plant.m[2]"`` → ``("plant.m", 2)``; raises :class:`StudyError`.

    Matrices (the gains ``Lambda``, ``K``, ``Gamma``, ``L``): the value times the identity, or
    ``X[i]`` one diagonal entry; vectors: every entry, or ``X[i]`` one; scalars take no index.
    The fields and their sizes are those of the scenario ``base`` (:func:`scenario_shapes`;
    the paper's without): on a three-link arm ``plant.m``, ``plant.l``, ``plant.lc``,
    ``plant.I``, ``q0`` have 3 entries, ``K`` 3 and ``Gamma``, ``L`` 9 diagonal entries.
    """
    shapes = scenario_shapes(base)
    text = str(name).strip()
    m = _AXIS_RE.match(text)
    field = None
    if m:
        field = m.group(1)
        if field in GAIN_SHAPES:
            field = f"gains.{field}"
    if field not in shapes:
        what = "field" if field and "." in field else "gain"
        example = "'plant.m[2]'" if base is not None and is_arm(base.plant) else "'plant.m1'"
        raise StudyError(
            f"unknown {what} name {name!r}: give a gain ({', '.join(GAIN_SHAPES)}, matrices and "
            f"vectors also as e.g. 'K[0]', 'Kk[1]') or an array leaf of the scenario by its "
            f"dotted name (e.g. 'sensor.frame_rate', 'sensor.latency', 'actuator.tau_max[0]', "
            f"{example})" + plant_hint(field, base))
    i = m.group(2)
    size = _axis_size(field, shapes)
    if i is not None:
        i = int(i)
        if size == 0:
            raise StudyError(f"{field} is a scalar and takes no index, got {name!r}")
        if i >= size:
            raise StudyError(f"index {i} out of range for {field} (size {size}: indices 0 to "
                             f"{size - 1}) in {name!r}")
    return field, i


def plant_hint(field, base) -> str:
    """``"; plant.m1 is a field of the paper's Plant, ..."``: why a ``plant.*`` name that the
    other plant kind has is not a field of ``base``'s plant, and which fields it has; ``""``
    for any other name."""
    if not field or not field.startswith("plant."):
        return ""
    from ..model.arm import PlanarArm, arm_n

    arm = base is not None and is_arm(base.plant)
    own = [k for k in scenario_shapes(base) if k.startswith("plant.")]
    other = [f"plant.{f.name}" for f in dataclasses.fields(Plant if arm else PlanarArm)]
    if field not in other:
        return ""
    if arm:
        n = arm_n(base.plant)
        return (f"; {field} is a field of the paper's 2-link Plant: this scenario's plant is a "
                f"{n}-link PlanarArm, whose fields are {', '.join(own)} (plant.l, plant.m, "
                f"plant.lc, plant.I and the friction have {n} entries: e.g. 'plant.m[{n - 1}]'"
                f" for link {n}, 'plant.m' for every link)")
    return (f"; {field} is a field of a planar n-link arm (jaxvs.PlanarArm, docs/model.md "
            f"§14): this scenario's plant is the paper's Plant, whose fields are "
            f"{', '.join(own)}")


def _axis_size(field, shapes=None):
    """Entries an axis can address one at a time: the diagonal of a matrix gain, the entries
    of a vector, 0 for a scalar (one-run ``shapes``, the paper's without)."""
    shape = (AXIS_SHAPES if shapes is None else shapes)[field]
    if field in MATRIX_FIELDS:
        return shape[0]
    if len(shape) > 1:
        raise StudyError(f"{field} has shape {shape}: only scalars, vectors and the matrix "
                         f"gains can be grid axes")
    return shape[0] if shape else 0


def axis_targets(name: str, base=None):
    """The ``(field, entry)`` pairs that axis ``name`` sets (entry ``None`` for a scalar;
    fields and sizes of the scenario ``base``, the paper's without)."""
    shapes = scenario_shapes(base)
    field, i = parse_axis_name(name, base)
    if i is not None:
        return [(field, i)]
    return [(field, j) for j in range(_axis_size(field, shapes))] or [(field, None)]


_ENTRY_RE = re.compile(r"^(.*)\[(\d+)\]$")


def split_entry(name: str):
    """``"plant.m[2]"`` → ``("plant.m", 2)``, ``"plant.m"`` → ``("plant.m", None)`` (syntax
    only; :func:`parse_axis_name` checks the field and the index)."""
    m = _ENTRY_RE.match(str(name))
    return (m.group(1), int(m.group(2))) if m else (str(name), None)


def get_value(tree, name: str):
    """The value of ``name`` in ``tree`` (a scenario, batched or not): the dotted field
    (:func:`get_field`), or with an index ``"field[i]"`` entry ``i`` of a vector leaf
    (``[..., i]``) or diagonal entry ``i`` of a matrix gain (``[..., i, i]``), leading batch
    axes kept."""
    field, i = split_entry(name)
    v = get_field(tree, field)
    if i is None:
        return v
    return v[..., i, i] if field in MATRIX_FIELDS else v[..., i]


def set_value(tree, name: str, value):
    """A copy of ``tree`` with ``name`` (as :func:`get_value`) replaced by ``value``: a whole
    field, or one entry of a vector leaf or the diagonal of a matrix gain (NumPy leaves are
    copied to float64; JAX arrays, also traced ones, by ``.at[...].set``)."""
    field, i = split_entry(name)
    if i is None:
        return set_field(tree, field, value)
    old = get_field(tree, field)
    ix = (Ellipsis, i, i) if field in MATRIX_FIELDS else (Ellipsis, i)
    if isinstance(old, jax.Array):
        new = old.at[ix].set(value)
    else:
        new = np.array(old, np.float64)
        new[ix] = value
    return set_field(tree, field, new)


def get_field(tree, field: str):
    """The value of the dotted field ``field`` (``"plant.m1"``, ``"sensor.latency"``) of a
    scenario (or any nested dataclass)."""
    for part in field.split("."):
        tree = getattr(tree, part)
    return tree


def set_field(tree, field: str, value):
    """A copy of ``tree`` (a scenario, or any nested dataclass with ``.replace``) with the
    dotted field ``field`` replaced by ``value``."""
    head, _, rest = field.partition(".")
    if not rest:
        return tree.replace(**{head: value})
    return tree.replace(**{head: set_field(getattr(tree, head), rest, value)})


def set_axis(batch, name, values, keep=None):
    """``batch`` (a scenario with NumPy leaves and a leading run axis ``n``) with axis
    ``name`` set to ``values`` (n,) (addressing as :func:`parse_axis_name`, with the fields
    and sizes of the batch's runs: ``"plant.m[2]"`` on a three-link arm); where ``keep``
    (n,) bool is True the run keeps its value (``values`` there are ignored, may be NaN)."""
    field, i = parse_axis_name(name, batch)
    v = np.asarray(values, np.float64).reshape(-1)
    old = np.asarray(get_field(batch, field), np.float64)
    if old.shape[:1] != v.shape:
        raise StudyError(f"axis {name!r}: {v.size} values for a batch of {old.shape[0]} runs")
    if keep is not None:
        v = np.where(keep, 0.0, v)
    a = _with_values(old, v, i, field in MATRIX_FIELDS, scalar=old.ndim == 1)
    if keep is not None:
        a = np.where(np.reshape(keep, (-1,) + (1,) * (a.ndim - 1)), old, a)
    return set_field(batch, field, a)


def set_gain(gains, name, values):
    """``gains`` (NumPy leaves with a leading batch axis ``n``) with ``name`` set to
    ``values`` (n,); see :func:`parse_gain_name` for the addressing (sizes those of
    ``gains``: ``K[2]`` of a three-link arm's 3 × 3 ``K``)."""
    sizes = {k: (np.shape(getattr(gains, k))[-1] if s else 0) for k, s in GAIN_SHAPES.items()}
    g, i = _parse_gain(name, sizes)
    v = np.asarray(values, np.float64)
    a = _with_values(getattr(gains, g), v, i, g in MATRIX_GAINS, scalar=sizes[g] == 0)
    return gains.replace(**{g: a})


def _with_values(old, v, i, matrix, scalar):
    """A float64 copy of the batched leaf ``old`` ((n,), (n, k) or (n, k, k)) with the values
    ``v`` (n,) put in: ``v`` itself for a ``scalar`` field, entry ``i`` (the diagonal entry of a
    matrix), or with ``i`` None every entry (a matrix: ``v`` times the identity)."""
    if scalar:
        return v.copy()
    a = np.array(old, np.float64)
    if i is not None:
        a[(slice(None), i, i) if matrix else (slice(None), i)] = v
        return a
    if matrix:
        return v[:, None, None] * np.eye(a.shape[-1])
    return np.repeat(v[:, None], a.shape[-1], 1)


def diagonal(gains, name: str):
    """The diagonal of gain ``name`` (matrices) or the gain itself (vectors), NumPy float64,
    leading batch axes kept."""
    g = np.asarray(getattr(gains, name), np.float64)
    return np.diagonal(g, axis1=-2, axis2=-1) if name in MATRIX_GAINS else g


def set_diagonal(gains, name: str, values):
    """``gains`` (NumPy leaves, any leading batch axes) with the diagonal of ``name``
    replaced by ``values`` (..., k); off-diagonal entries are kept. A scalar gain takes
    ``values`` of its batch shape or with a trailing axis of size 1 (the tuner's form)."""
    g = np.array(getattr(gains, name), np.float64)
    v = np.asarray(values, np.float64)
    if not GAIN_SHAPES[name] and v.ndim == g.ndim + 1 and v.shape[-1] == 1:
        v = v[..., 0]
    v = np.broadcast_to(v, g.shape[:g.ndim - (name in MATRIX_GAINS)])
    if name in MATRIX_GAINS:
        k = np.arange(g.shape[-1])
        g[..., k, k] = v
    else:
        g = v.copy()
    return gains.replace(**{name: g})


def parse_range(text: str):
    """Values from ``"a:b:n"`` (linspace), ``"log:a:b:n"`` (logspace, a, b > 0) or
    ``"v1,v2,…"``; raises :class:`StudyError` on an empty or malformed range."""
    s = str(text).strip()
    log = s.startswith("log:")
    try:
        if ":" in s:
            a, b, n = (s[4:] if log else s).split(":")
            a, b, n = float(a), float(b), int(n)
        else:
            v = np.array([float(x) for x in s.split(",") if x.strip()])
    except ValueError as exc:  # not numbers, or not three parts
        raise StudyError(f"cannot parse range {text!r}: use a:b:n, log:a:b:n or v1,v2,...") \
            from exc
    if ":" in s:
        if not (np.isfinite(a) and np.isfinite(b)):
            raise StudyError(f"range ends must be finite numbers, got {text!r}")
        if log and (a <= 0 or b <= 0):
            raise StudyError(f"log range needs positive ends a, b (log:a:b:n, a geometric "
                             f"range), got {text!r}")
        if n > RUNS_MAX:
            raise StudyError(f"range {text!r} has n = {n} values: at most {RUNS_MAX} (the runs "
                             f"of one study)")
        v = (np.array([]) if n <= 0 else np.geomspace(a, b, n) if log
             else np.linspace(a, b, n))
    if v.size == 0:
        raise StudyError(f"empty range {text!r}")
    return v


def parse_axes(specs, mode="product", base=None, *, check_names=True):
    """Grid axes ``{name: values}`` from ``["NAME=RANGE", ...]`` (``--axis``): a gain name
    (:func:`parse_gain_name`) or a dotted field of the scenario (:func:`parse_axis_name`:
    ``sensor.latency``, ``plant.m[2]`` on a planar arm) and a range (:func:`parse_range`)
    each, names and sizes those of the scenario ``base`` (the paper's without); raises
    :class:`StudyError` for a spec without ``=``, an axis given twice, and (as
    :func:`jaxvs.studies.grid_points` with ``mode``) axes that set the same entry or hold
    non-finite values. ``check_names=False``: the syntax and the ranges alone (the scenario
    is not built yet; check the names against it later)."""
    from .grid import grid_points

    axes = {}
    for spec in specs:
        name, sep, rng = spec.partition("=")
        name = name.strip()
        if not sep:
            raise StudyError(f"must be NAME=RANGE, got {spec!r}")
        if check_names:
            if "." in name:
                parse_axis_name(name, base)
            else:
                parse_gain_name(name, base)
        if name in axes:
            raise StudyError(f"axis {name} given twice")
        axes[name] = parse_range(rng)
    if check_names:
        grid_points(axes, mode, base=base)
    return axes
