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
``"q0[1]"``; the table is :data:`jaxvs.sim.scenario.FIELD_SHAPES`).
"""

from __future__ import annotations

import re

import numpy as np

from ..model.controller import GAIN_SHAPES, Gains  # noqa: F401 (GAIN_SHAPES: the one table)
from ..errors import StudyError
from ..sim.scenario import FIELD_SHAPES

MATRIX_GAINS = tuple(k for k, s in GAIN_SHAPES.items() if len(s) == 2)
DIAGONAL_GAINS = tuple(k for k, s in GAIN_SHAPES.items() if len(s) >= 1)


def diagonal_size(name: str) -> int:
    """Number of diagonal entries of gain ``name`` (0 for a scalar)."""
    s = GAIN_SHAPES[name]
    return s[0] if s else 0


_GAIN_RE = re.compile(r"^(?:gains\.)?([A-Za-z]\w*)(?:\[(\d+)\])?$")


def parse_gain_name(name: str):
    """``"K"`` → ``("K", None)``, ``"Kk[1]"`` → ``("Kk", 1)``; raises :class:`StudyError`.

    Matrices: the value times the identity, or ``X[i]`` one diagonal entry; vectors: every
    entry, or ``X[i]`` one; scalars take no index.
    """
    m = _GAIN_RE.match(str(name).strip())
    if not m or m.group(1) not in GAIN_SHAPES:
        raise StudyError(f"unknown gain name {name!r}; valid: {', '.join(GAIN_SHAPES)} "
                         f"(matrices/vectors also as e.g. 'K[0]', 'Kk[1]')")
    g, i = m.group(1), m.group(2)
    size = diagonal_size(g)
    if i is not None:
        i = int(i)
        if size == 0:
            raise StudyError(f"gain {g} is a scalar and takes no index, got {name!r}")
        if i >= size:
            raise StudyError(f"index {i} out of range for {g} (size {size}) in {name!r}")
    return g, i


def targets(name: str):
    """The ``(gain, entry)`` pairs that ``name`` sets (entry ``None`` for a scalar)."""
    g, i = parse_gain_name(name)
    if i is not None:
        return [(g, i)]
    return [(g, j) for j in range(diagonal_size(g))] or [(g, None)]


# Study axes: every array leaf of a scenario by its dotted name; gains also by their short name.
AXIS_SHAPES = dict(FIELD_SHAPES)
MATRIX_FIELDS = tuple(f"gains.{g}" for g in MATRIX_GAINS)
_AXIS_RE = re.compile(r"^([A-Za-z_][\w.]*?)(?:\[(\d+)\])?$")


def parse_axis_name(name: str):
    """The scenario field and entry a study axis sets: ``"K"`` → ``("gains.K", None)``,
    ``"Lambda[1]"`` → ``("gains.Lambda", 1)``, ``"sensor.frame_rate"`` →
    ``("sensor.frame_rate", None)``, ``"actuator.tau_max[0]"`` → ``("actuator.tau_max", 0)``;
    raises :class:`StudyError`.

    Matrices (the gains ``Lambda``, ``K``, ``Gamma``, ``L``): the value times the identity, or
    ``X[i]`` one diagonal entry; vectors: every entry, or ``X[i]`` one; scalars take no index.
    """
    text = str(name).strip()
    m = _AXIS_RE.match(text)
    field = None
    if m:
        field = m.group(1)
        if field in GAIN_SHAPES:
            field = f"gains.{field}"
    if field not in AXIS_SHAPES:
        what = "field" if field and "." in field else "gain"
        raise StudyError(
            f"unknown {what} name {name!r}: give a gain ({', '.join(GAIN_SHAPES)}, matrices and "
            f"vectors also as e.g. 'K[0]', 'Kk[1]') or an array leaf of the scenario by its "
            f"dotted name (e.g. 'sensor.frame_rate', 'sensor.latency', 'actuator.tau_max[0]', "
            f"'plant.m1')")
    i = m.group(2)
    size = _axis_size(field)
    if i is not None:
        i = int(i)
        if size == 0:
            raise StudyError(f"{field} is a scalar and takes no index, got {name!r}")
        if i >= size:
            raise StudyError(f"index {i} out of range for {field} (size {size}) in {name!r}")
    return field, i


def _axis_size(field):
    """Entries an axis can address one at a time: the diagonal of a matrix gain, the entries
    of a vector, 0 for a scalar."""
    shape = AXIS_SHAPES[field]
    if field in MATRIX_FIELDS:
        return shape[0]
    if len(shape) > 1:
        raise StudyError(f"{field} has shape {shape}: only scalars, vectors and the matrix "
                         f"gains can be grid axes")
    return shape[0] if shape else 0


def axis_targets(name: str):
    """The ``(field, entry)`` pairs that axis ``name`` sets (entry ``None`` for a scalar)."""
    field, i = parse_axis_name(name)
    if i is not None:
        return [(field, i)]
    return [(field, j) for j in range(_axis_size(field))] or [(field, None)]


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
    ``name`` set to ``values`` (n,) (addressing as :func:`parse_axis_name`); where ``keep``
    (n,) bool is True the run keeps its value (``values`` there are ignored, may be NaN)."""
    field, i = parse_axis_name(name)
    v = np.asarray(values, np.float64).reshape(-1)
    old = np.asarray(get_field(batch, field), np.float64)
    if old.shape[:1] != v.shape:
        raise StudyError(f"axis {name!r}: {v.size} values for a batch of {old.shape[0]} runs")
    if keep is not None:
        v = np.where(keep, 0.0, v)
    a = old.copy()
    if old.ndim == 1:
        a = v.copy()
    elif i is not None:
        if field in MATRIX_FIELDS:
            a[:, i, i] = v
        else:
            a[:, i] = v
    elif field in MATRIX_FIELDS:
        a = v[:, None, None] * np.eye(old.shape[-1])
    else:
        a = np.repeat(v[:, None], old.shape[-1], 1)
    if keep is not None:
        a = np.where(np.reshape(keep, (-1,) + (1,) * (a.ndim - 1)), old, a)
    return set_field(batch, field, a)


def set_gain(gains, name, values):
    """``gains`` (NumPy leaves with a leading batch axis ``n``) with ``name`` set to
    ``values`` (n,); see :func:`parse_gain_name` for the addressing."""
    g, i = parse_gain_name(name)
    v = np.asarray(values, np.float64)
    a = np.array(getattr(gains, g), np.float64)
    size = diagonal_size(g)
    if size == 0:
        a = v.copy()
    elif i is not None:
        if g in MATRIX_GAINS:
            a[:, i, i] = v
        else:
            a[:, i] = v
    elif g in MATRIX_GAINS:
        a = v[:, None, None] * np.eye(size)
    else:
        a = np.repeat(v[:, None], size, 1)
    return gains.replace(**{g: a})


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
    s = text.strip()
    try:
        if s.startswith("log:"):
            a, b, n = s[4:].split(":")
            a, b, n = float(a), float(b), int(n)
            if a <= 0 or b <= 0:
                raise StudyError(f"log range needs positive ends, got {text!r}")
            v = np.geomspace(a, b, n) if n > 0 else np.array([])
        elif ":" in s:
            a, b, n = s.split(":")
            v = np.linspace(float(a), float(b), int(n)) if int(n) > 0 else np.array([])
        else:
            v = np.array([float(x) for x in s.split(",") if x.strip()])
    except ValueError as exc:
        raise StudyError(f"cannot parse range {text!r}: use a:b:n, log:a:b:n or v1,v2,...") \
            from exc
    if v.size == 0:
        raise StudyError(f"empty range {text!r}")
    return v


def parse_axes(specs, mode="product"):
    """Grid axes ``{name: values}`` from ``["NAME=RANGE", ...]`` (``--axis``): a gain name
    (:func:`parse_gain_name`) and a range (:func:`parse_range`) each; raises
    :class:`StudyError` for a spec without ``=``, an axis given twice, and (as
    :func:`jaxvs.studies.grid_points` with ``mode``) axes that set the same entry or hold
    non-finite values."""
    from .grid import grid_points

    axes = {}
    for spec in specs:
        name, sep, rng = spec.partition("=")
        name = name.strip()
        if not sep:
            raise StudyError(f"must be NAME=RANGE, got {spec!r}")
        parse_gain_name(name)
        if name in axes:
            raise StudyError(f"axis {name} given twice")
        axes[name] = parse_range(rng)
    grid_points(axes, mode)
    return axes
