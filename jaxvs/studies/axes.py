"""Study axes: names such as ``"K[1]"``, ``"controller.Kd"`` or ``"sensor.frame_rate"``, setting
them on a batch of runs, gain sets, and value ranges such as ``"log:2:200:16"``.

Names are parsed by :mod:`jaxvs.sim.fields` (one place for validation, axes, uncertainty
models and the tuner): any array leaf of a :class:`~jaxvs.Scenario` by its dotted name
(``"sensor.frame_rate"``, ``"actuator.tau_max[0]"``, ``"plant.m1"``, ``"q0[1]"``), the
control law's leaves under ``controller.`` (the paper's ``controller.K``, a user law's
``controller.Kd``, ``"controller.Kp[0]"``), and the gains' short names ``Lambda``, ``K``,
``Gamma``, ``L`` (the paper's law, docs/model.md §6–§7), ``Mm``, ``Bb``, ``Kk`` (the
impedance diagonals, §5), ``b0``, ``b1`` (the velocity filter, §4), and ``gains.K``,
``theta_hat0`` as before. A square 2-D leaf of the law is a matrix gain: its value times the
identity, or ``X[i]`` one diagonal entry; vectors: every entry, or ``X[i]`` one; scalars take
no index.

The fields and sizes are those of the scenario given (the study's base; the paper's without):
on a planar n-link arm (:class:`~jaxvs.PlanarArm`, docs/model.md §14) ``"plant.m"`` is every
link mass, ``"plant.m[2]"`` the mass of link 3, ``"K[2]"`` a diagonal entry of the 3 × 3
``K``, ``"Gamma[8]"`` of the 9 × 9 ``Gamma``. An index out of range, an index on a scalar, or
a field the scenario does not have (``"plant.m1"`` on an arm, ``"K"`` on a law without ``K``)
is a :class:`~jaxvs.errors.StudyError` naming the field and its valid range.
"""

from __future__ import annotations

from typing import Mapping

import numpy as np

from .._checks import RUNS_MAX
from ..errors import StudyError
from ..model.controller import GAIN_SHAPES  # noqa: F401 (the paper's gain shapes, re-exported)
from ..sim import fields
from ..sim.fields import get_value, plant_hint, set_value  # noqa: F401 (re-exported)

# The paper scenario's one-run shapes (jaxvs.sim.scenario.FIELD_SHAPES).
AXIS_SHAPES = fields.shapes(None)


def scenario_shapes(base=None) -> dict:
    """``{dotted name: one-run shape}`` of the scenario ``base``
    (:func:`jaxvs.sim.fields.shapes`; a batch of runs gives its runs' shapes), or the
    paper's table :data:`AXIS_SHAPES` when ``base`` is None."""
    return fields.shapes(base)


def resolve(name, base=None) -> fields.Address:
    """The :class:`~jaxvs.sim.fields.Address` of a study axis ``name`` in ``base`` (the
    paper's without); raises :class:`~jaxvs.StudyError`. A whole field must be a scalar, a vector
    or a matrix gain (other arrays are not grid axes)."""
    addr = fields.resolve(name, base, error=StudyError)
    if addr.entry is None and addr.size is None:
        raise StudyError(f"{addr.field} has shape {addr.shape}: only scalars, vectors and "
                         f"square matrices of the control law can be grid axes")
    return addr


def parse_axis_name(name: str, base=None):
    """The scenario field (canonical dotted name) and entry a study axis sets: ``"K"`` →
    ``("controller.K", None)``, ``"Lambda[1]"`` → ``("controller.Lambda", 1)``,
    ``"controller.Kd"`` → ``("controller.Kd", None)``, ``"sensor.frame_rate"`` →
    ``("sensor.frame_rate", None)``, on a planar arm ``"plant.m[2]"`` → ``("plant.m", 2)``;
    raises :class:`~jaxvs.StudyError` (module docstring)."""
    addr = resolve(name, base)
    return addr.field, addr.entry


def parse_gain_name(name: str, base=None):
    """As :func:`parse_axis_name` for a gain: a leaf of the control law or of the filters'
    gains (``"K[1]"`` → ``("controller.K", 1)``, ``"b0"`` → ``("gains.b0", None)``); any
    other field is refused."""
    addr = resolve(name, base)
    if not addr.field.startswith((fields.LAW, fields.FILTERS)):
        raise StudyError(f"{name!r} is not a gain (a leaf of the control law, controller.*, or "
                         f"of the filters, gains.*)")
    return addr.field, addr.entry


def axis_targets(name: str, base=None):
    """The ``(field, entry)`` pairs that axis ``name`` sets (entry ``None`` for a scalar;
    fields and sizes of the scenario ``base``, the paper's without)."""
    return resolve(name, base).targets()


targets = axis_targets


def split_entry(name: str):
    """``"plant.m[2]"`` → ``("plant.m", 2)``, ``"K"`` → ``("controller.K", None)`` (syntax and
    aliases only; :func:`parse_axis_name` checks the field and the index); raises
    :class:`~jaxvs.StudyError` on a malformed name."""
    try:
        return fields.split(name)
    except ValueError as exc:
        raise StudyError(str(exc)) from None


def get_field(tree, field: str):
    """The value of the dotted field ``field`` (aliases resolved) of a scenario."""
    return fields.get(tree, field)


def set_field(tree, field: str, value):
    """A copy of the scenario ``tree`` with the dotted field ``field`` replaced by ``value``."""
    return fields.set_leaf(tree, field, value)


def set_axis(batch, name, values, keep=None):
    """``batch`` (a scenario with NumPy leaves and a leading run axis ``n``) with axis
    ``name`` set to ``values`` (n,) (addressing as :func:`parse_axis_name`, with the fields
    and sizes of the batch's runs: ``"plant.m[2]"`` on a three-link arm); where ``keep``
    (n,) bool is True the run keeps its value (``values`` there are ignored, may be NaN)."""
    addr = resolve(name, batch)
    v = np.asarray(values, np.float64).reshape(-1)
    old = np.asarray(fields.get(batch, addr.field), np.float64)
    if old.shape[:1] != v.shape:
        raise StudyError(f"axis {name!r}: {v.size} values for a batch of {old.shape[0]} runs")
    if keep is not None:
        v = np.where(keep, 0.0, v)
    a = fields.put(old, v, addr)
    if keep is not None:
        a = np.where(np.reshape(keep, (-1,) + (1,) * (a.ndim - 1)), old, a)
    return fields.set_leaf(batch, addr.field, a)


def set_gain(batch, name, values):
    """``batch`` (a scenario with NumPy leaves and a leading run axis ``n``) with the gain
    ``name`` set to ``values`` (n,) (:func:`parse_gain_name`; :func:`set_axis`)."""
    parse_gain_name(name, batch)
    return set_axis(batch, name, values)


def diagonal(tree, name: str):
    """The diagonal of the matrix gain ``name``, or the leaf itself (vectors, scalars), NumPy
    float64, leading batch axes kept (:func:`jaxvs.sim.fields.diagonal`)."""
    return fields.diagonal(tree, name)


def set_diagonal(tree, name: str, values):
    """``tree`` with the diagonal of ``name`` replaced by ``values``
    (:func:`jaxvs.sim.fields.set_diagonal`)."""
    return fields.set_diagonal(tree, name, values)


def _real_array(value):
    """``value`` as a float64 array when it is real numbers (a number, a rectangular nested
    sequence or an array of them; NumPy scalars too), else None: a string, a bool, None, an
    object, a ragged list."""
    def real(x):
        if isinstance(x, (list, tuple)):
            return all(real(y) for y in x)
        if isinstance(x, np.ndarray):
            return x.dtype.kind in "iuf"
        return (isinstance(x, (int, float, np.integer, np.floating))
                and not isinstance(x, (bool, np.bool_)))

    if not real(value):
        return None
    try:
        return np.asarray(value, np.float64)
    except ValueError:  # ragged
        return None


def with_gains(tree, gains: Mapping, what="gains"):
    """``tree`` (a scenario, batched or not) with a gain set ``{name: value}`` put in: each
    name as :func:`parse_axis_name` (``"K"``, ``"b0"``, ``"controller.Kd"``,
    ``"controller.K"``, ``"K[1]"``), each value the leaf's whole one-run value, or (matrix
    gains, vectors) its diagonal or entries, or one number for every entry of the diagonal
    (off-diagonal entries kept); the same in every run. Raises :class:`~jaxvs.StudyError` naming
    ``what`` (None: no prefix) and the gain. (The form of ``tuned_gains.json``, and of
    ``--gains`` files.)"""
    pre = "" if what is None else f"{what}: "
    if not isinstance(gains, Mapping):
        raise StudyError(f"{pre}a gain set must be a mapping {{gain name: value}}, got "
                         f"{type(gains).__name__}")
    for name, value in gains.items():
        try:
            addr = resolve(name, tree)
        except StudyError as exc:
            raise StudyError(f"{pre}{exc}") from None
        a = _real_array(value)  # (a non-finite value is named by the scenario's validation)
        if a is None:
            raise StudyError(f"{pre}{name} must be a number or an array of numbers, got "
                             f"{value!r:.60}")
        old = np.asarray(fields.get(tree, addr.field))
        nb = old.ndim - len(addr.shape)
        if addr.entry is None and a.shape == addr.shape:
            tree = fields.set_leaf(tree, addr.field, np.broadcast_to(a, old.shape).copy())
            continue
        try:
            tree = (fields.set_value(tree, name, np.broadcast_to(a, old.shape[:nb]))
                    if addr.entry is not None else fields.set_diagonal(tree, name, a))
        except ValueError:
            want = "a number" if addr.entry is not None or not addr.shape else (
                f"{addr.shape} or its diagonal ({addr.size},)" if addr.diagonal else
                f"{addr.shape}")
            raise StudyError(f"{pre}{name} has shape {a.shape}; give {want}") from None
    return tree


def read_gains(path, base, what="--gains"):
    """``base`` (a scenario) with the gain set of the JSON file ``path``: ``{name: value or
    diagonal}``, or ``{"tuned": {...}}`` as the tuners' ``tuned_gains.json``; names as
    :func:`with_gains` (``"K"``, ``"b0"``, ``"gains.K"``, ``"controller.Kd"``). Raises
    :class:`~jaxvs.StudyError` naming ``what``, the file and the problem."""
    import json
    from pathlib import Path

    try:
        data = json.loads(Path(path).read_text())
    except (OSError, ValueError) as exc:
        raise StudyError(f"{what}: cannot read {path}: {exc}") from exc
    if isinstance(data, dict) and isinstance(data.get("tuned"), dict):
        data = data["tuned"]
    if not isinstance(data, dict) or not data:
        raise StudyError(f"{what}: {path} must hold a JSON object {{gain: value}}")
    return with_gains(base, data, f"{what} {path}")


def parse_range(text: str):
    """Values from ``"a:b:n"`` (linspace), ``"log:a:b:n"`` (logspace, a, b > 0) or
    ``"v1,v2,…"``; raises :class:`~jaxvs.StudyError` on an empty or malformed range."""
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
    """Grid axes ``{name: values}`` from ``["NAME=RANGE", ...]`` (``--axis``): a name
    (:func:`parse_axis_name`: a gain, a leaf of the law ``controller.Kd``, ``sensor.latency``,
    ``plant.m[2]`` on a planar arm) and a range (:func:`parse_range`) each, names and sizes
    those of the scenario ``base`` (the paper's without); raises :class:`~jaxvs.StudyError` for a
    spec without ``=``, an axis given twice, and (as :func:`jaxvs.studies.grid_points` with
    ``mode``) axes that set the same entry or hold non-finite values. ``check_names=False``:
    the syntax and the ranges alone (the scenario is not built yet; check the names against
    it later)."""
    from .grid import grid_points

    axes = {}
    for spec in specs:
        name, sep, rng = spec.partition("=")
        name = name.strip()
        if not sep:
            raise StudyError(f"must be NAME=RANGE, got {spec!r}")
        if check_names:
            resolve(name, base)
        else:
            split_entry(name)
        if name in axes:
            raise StudyError(f"axis {name} given twice")
        axes[name] = parse_range(rng)
    if check_names:
        grid_points(axes, mode, base=base)
    return axes
