"""Field addressing: every array leaf of a :class:`~jaxvs.Scenario` by its dotted name, in one
module. Validation, study axes, uncertainty models, the tuner, the sensitivity study and the
gain files read names here only.

A name is ``a.b.c`` (the attribute path from the scenario: ``plant.m1``, ``sensor.latency``,
``controller.K``, a user law's ``controller.Kp``) with an optional entry ``[i]`` (``q0[1]``,
``plant.m[2]``, ``controller.K[1]``). Older names keep working (:data:`ALIASES`):
``gains.K``, ``gains.Lambda``, ``gains.Gamma``, ``gains.L`` and ``theta_hat0`` name the
paper's law's leaves ``controller.*``; the gains' short names (:data:`GAIN_NAMES`) ``K``,
``Lambda``, ``Gamma``, ``L`` (the law's) and ``Mm``, ``Bb``, ``Kk``, ``b0``, ``b1`` (the
filters', docs/model.md §4–§5) name them too.

Which entries a name addresses (:class:`Address`): a square 2-D leaf of the control law is a
matrix gain addressed on its diagonal (``K[1]`` is ``K[1, 1]``; the paper's ``Lambda``
(2, 2), ``K`` (n, n), ``Gamma``, ``L`` (p, p), eq. 15 and 18); a vector leaf entry by entry
(``plant.m[2]``, ``Kk[1]``); a scalar takes no index; any other array (a pattern's offsets
(m, 2)) only as a whole. A name that the scenario does not have, or an index out of range, is
refused naming the field and its valid range (:func:`resolve`).

Shapes are declared by each kind (a class attribute ``SHAPES``: ``{field: shape}`` with the
symbols ``"n"`` joints, ``"p"`` parameters, ``"m"`` feature points; unlisted fields are
scalars); a class without the table (a user's law) has the shapes of its own leaves, less the
scenario's batch axes. Without a scenario, names and shapes are the paper's
(:data:`jaxvs.sim.scenario.FIELD_SHAPES`).
"""

from __future__ import annotations

import dataclasses
import re

import jax
import numpy as np

from ..errors import ScenarioError

#: older names of leaves, and the gains' short names: name -> dotted name
ALIASES = {"gains.Lambda": "controller.Lambda", "gains.K": "controller.K",
           "gains.Gamma": "controller.Gamma", "gains.L": "controller.L",
           "theta_hat0": "controller.theta_hat0",
           "Lambda": "controller.Lambda", "K": "controller.K", "Gamma": "controller.Gamma",
           "L": "controller.L", "Mm": "gains.Mm", "Bb": "gains.Bb", "Kk": "gains.Kk",
           "b0": "gains.b0", "b1": "gains.b1"}
#: the gains' short names (study axes, the tuner, gain files), in this order
GAIN_NAMES = ("Lambda", "K", "Gamma", "L", "Mm", "Bb", "Kk", "b0", "b1")
LAW, FILTERS = "controller.", "gains."  # the control law's leaves, the filters' gains

_NAME_RE = re.compile(r"^([A-Za-z_][\w.]*?)(?:\[(\d+)\])?$")


def canonical(name: str) -> str:
    """The dotted name a name or alias stands for (no entry): ``"gains.K"`` → ``"controller.K"``."""
    return ALIASES.get(name, name)


def short_name(field: str) -> str:
    """The short name of a canonical field when it has one (``"controller.K"`` → ``"K"``,
    ``"gains.b0"`` → ``"b0"``), else the field itself (``"controller.Kd"``)."""
    return next((g for g in GAIN_NAMES if ALIASES[g] == field), field)


def split(name: str):
    """``"plant.m[2]"`` → ``("plant.m", 2)``, ``"K"`` → ``("controller.K", None)`` (aliases
    resolved; syntax only). Raises ``ValueError`` on a malformed name."""
    m = _NAME_RE.match(str(name).strip())
    if not m:
        raise ValueError(f"malformed field name {name!r}: a dotted name with an optional "
                         f"entry, e.g. 'plant.m1', 'q0[1]', 'controller.K[0]'")
    return canonical(m.group(1)), (None if m.group(2) is None else int(m.group(2)))


def _children(obj):
    """``[(field, value)]`` of a dataclass pytree's array children (static fields and
    absent optional groups skipped)."""
    out = []
    for f in dataclasses.fields(obj):
        if f.metadata.get("static"):
            continue
        v = getattr(obj, f.name)
        if v is None:
            continue
        out.append((f.name, v))
    return out


def walk(obj, prefix=""):
    """``[(dotted name, leaf value, owner, field)]`` of every array leaf under ``obj``, depth
    first in field order (a nested dataclass's leaves under ``name.field``)."""
    out = []
    for name, v in _children(obj):
        dotted = f"{prefix}{name}"
        if dataclasses.is_dataclass(v):
            out.extend(walk(v, dotted + "."))
        else:
            out.append((dotted, v, obj, name))
    return out


def leaves(sc) -> list:
    """``[(dotted name, value)]`` of every array leaf of the scenario ``sc``."""
    return [(name, v) for name, v, _, _ in walk(sc)]


def batch_ndim(sc) -> int:
    """Leading batch axes of a scenario (those of ``q0``, a vector of n joints per run)."""
    return max(np.ndim(sc.q0) - 1, 0)


def sizes(sc) -> dict:
    """The symbols of the shape tables for ``sc``: ``n`` joints, ``p`` parameters, ``m``
    feature points (1 without a pattern)."""
    return {"n": sc.plant.n, "p": sc.plant.n_params,
            "m": 1 if sc.pattern is None else sc.pattern.m}


def shapes(sc) -> dict:
    """``{dotted name: one run's shape}`` of every array leaf of ``sc``, in field order (the
    kinds' ``SHAPES`` tables; a class without one: its leaves' shapes less the batch axes);
    ``sc`` None: the paper scenario's."""
    if sc is None:
        from .scenario import FIELD_SHAPES

        return FIELD_SHAPES
    sym, nb = sizes(sc), batch_ndim(sc)
    out = {}
    for name, v, owner, field in walk(sc):
        table = getattr(type(owner), "SHAPES", None)
        if table is None:
            out[name] = tuple(np.shape(v)[nb:])
        else:
            out[name] = tuple(sym[d] if isinstance(d, str) else d for d in table.get(field, ()))
    return out


def get(sc, name: str):
    """The value of the leaf ``name`` (dotted, aliases resolved; no entry)."""
    return _get(sc, canonical(name))


def set_leaf(sc, name: str, value):
    """``sc`` with the leaf ``name`` (dotted, aliases resolved) replaced by ``value``."""
    return _set(sc, canonical(name), value)


def _get(obj, path):
    for part in path.split("."):
        obj = getattr(obj, part)
    return obj


def _set(obj, path, value):
    head, _, rest = path.partition(".")
    if not rest:
        return obj.replace(**{head: value})
    return obj.replace(**{head: _set(getattr(obj, head), rest, value)})


# --- which entries a name addresses ------------------------------------------------------------

def is_diagonal(field: str, shape) -> bool:
    """Whether the leaf ``field`` of one-run ``shape`` is a matrix gain addressed on its
    diagonal: a square 2-D leaf of the control law (``controller.K`` (n, n))."""
    return field.startswith(LAW) and len(shape) == 2 and shape[0] == shape[1]


def entry_count(field: str, shape):
    """Entries addressable one at a time: the diagonal of a matrix gain, the entries of a
    vector, 0 for a scalar, None for any other array (addressed only as a whole)."""
    if is_diagonal(field, shape):
        return shape[0]
    if len(shape) <= 1:
        return shape[0] if shape else 0
    return None


@dataclasses.dataclass(frozen=True)
class Address:
    """What a name addresses in a scenario: ``name`` as given, ``field`` the canonical dotted
    name, ``entry`` its index (None: the whole field), ``shape`` one run's shape of the field.
    ``diagonal``: a matrix gain, addressed on its diagonal; ``size``: entries addressable one
    at a time (:func:`entry_count`)."""

    name: str
    field: str
    entry: int | None
    shape: tuple

    @property
    def diagonal(self) -> bool:
        return is_diagonal(self.field, self.shape)

    @property
    def size(self):
        return entry_count(self.field, self.shape)

    def targets(self) -> list:
        """``[(field, entry)]`` the name sets: its entry, or every entry of a vector or of a
        matrix gain's diagonal, ``[(field, None)]`` for a scalar or an array set whole."""
        if self.entry is not None:
            return [(self.field, self.entry)]
        return [(self.field, j) for j in range(self.size or 0)] or [(self.field, None)]


def resolve(name, sc=None, *, error=ScenarioError) -> Address:
    """The :class:`Address` of ``name`` in the scenario ``sc`` (its fields and one-run shapes,
    batched or not; the paper's without). Raises ``error`` for a malformed name, a field ``sc``
    does not have (naming the fields it has, :func:`unknown`), an index on a scalar or on an
    array that is neither a vector nor a matrix gain, and an index out of range."""
    try:
        field, entry = split(name)
    except ValueError as exc:
        raise error(str(exc)) from None
    table = shapes(sc)
    if field not in table:
        raise error(unknown(name, field, sc))
    addr = Address(str(name).strip(), field, entry, tuple(table[field]))
    if entry is not None:
        size = addr.size
        if size == 0:
            raise error(f"{field} is a scalar and takes no index, got {name!r}")
        if size is None:
            raise error(f"{field} has shape {addr.shape}; an index addresses an entry of a "
                        f"vector or the diagonal of a square matrix of the control law, got "
                        f"{name!r}")
        if entry >= size:
            raise error(f"index {entry} out of range for {field} (size {size}: indices 0 to "
                        f"{size - 1}) in {name!r}")
    return addr


def law_leaves(sc=None) -> list:
    """Dotted names of the control law's leaves (``controller.*``) of ``sc`` (the paper's
    without)."""
    return [k for k in shapes(sc) if k.startswith(LAW)]


def law_name(sc=None) -> str:
    """The class name of the scenario's control law (``"AdaptiveLaw"`` without one)."""
    return "AdaptiveLaw" if sc is None else type(sc.controller).__name__


def unknown(name, field, sc=None) -> str:
    """Why ``name`` (the canonical ``field``) is not a leaf of ``sc``, with the names it has."""
    table = shapes(sc)
    law = law_name(sc)
    own = ", ".join(law_leaves(sc)) or "none"
    if field.startswith(LAW):
        return (f"unknown field name {name!r}: the control law {law} has no leaf "
                f"{field[len(LAW):]} (its leaves: {own})")
    hint = (f" (the law's leaf is 'controller.{field}')"
            if "." not in field and f"{LAW}{field}" in table else "")
    gains = ", ".join(g for g in GAIN_NAMES if ALIASES[g] in table)
    example = ("'plant.m[2]'" if sc is not None and "plant.m" in table else "'plant.m1'")
    return (f"unknown field name {name!r}{hint}: give a gain ({gains}; matrices and vectors "
            f"also as e.g. 'K[0]', 'Kk[1]'), a leaf of the control law {law} ({own}) or "
            f"another array leaf of the scenario by its dotted name (e.g. "
            f"'sensor.frame_rate', 'sensor.latency', 'actuator.tau_max[0]', {example})"
            + plant_hint(field, sc) + kind_hint(field, sc))


def kind_hint(field, sc) -> str:
    """``"; obstacle.normal is a leaf of a wall (jaxvs.Wall): this scenario's obstacle is a
    circle ..."``: why a ``path.*`` or ``obstacle.*`` name that the other shipped kind has is
    not a leaf of ``sc``'s (a circle path reads no direction, a circle obstacle no normal:
    the kinds carry only what they read); ``""`` for any other name."""
    from ..model.impedance import Obstacle, Wall
    from ..model.target import CirclePath, LinePath

    role, _, leaf = (field or "").partition(".")
    kinds = {"path": (CirclePath, LinePath), "obstacle": (Obstacle, Wall)}.get(role)
    if not kinds or not leaf:
        return ""
    mine = type(getattr(sc, role)) if sc is not None else kinds[0]
    others = [k for k in kinds if k is not mine
              and leaf in {f.name for f in dataclasses.fields(k)}]
    if not others:
        return ""
    other = others[0]
    own = ", ".join(f"{role}.{f.name}" for f in dataclasses.fields(mine))
    return (f"; {field} is a leaf of a {other.KIND} {role} (jaxvs.{other.__name__}), read "
            f"only by one: this scenario's {role} is a {getattr(mine, 'KIND', mine.__name__)} "
            f"(jaxvs.{mine.__name__}), whose leaves are {own}")


def plant_hint(field, sc) -> str:
    """``"; plant.m1 is a field of the paper's Plant, ..."``: why a ``plant.*`` name that the
    other shipped arm has is not a field of ``sc``'s plant, and which fields it has; ``""``
    for any other name."""
    if not field or not field.startswith("plant."):
        return ""
    from ..model.planar.params import PlanarArm
    from ..model.dynamics import Plant

    mine = type(Plant() if sc is None else sc.plant)
    if mine not in (Plant, PlanarArm):
        return ""
    arm = mine is PlanarArm
    own = [k for k in shapes(sc) if k.startswith("plant.")]
    other = [f"plant.{f.name}" for f in dataclasses.fields(Plant if arm else PlanarArm)]
    if field not in other:
        return ""
    if arm:
        n = sc.plant.n
        return (f"; {field} is a field of the paper's 2-link Plant: this scenario's plant is a "
                f"{n}-link PlanarArm, whose fields are {', '.join(own)} (plant.l, plant.m, "
                f"plant.lc, plant.I and the friction have {n} entries: e.g. 'plant.m[{n - 1}]'"
                f" for link {n}, 'plant.m' for every link)")
    return (f"; {field} is a field of a planar n-link arm (jaxvs.PlanarArm, docs/model.md "
            f"§14): this scenario's plant is the paper's Plant, whose fields are "
            f"{', '.join(own)}")


def tunable(sc=None) -> dict:
    """``{dotted name: Address}`` of the leaves the tuner may vary: every leaf of the control
    law or of the filters' gains that is a scalar, a vector or a matrix gain (tuned on its
    diagonal), in field order (the paper's without ``sc``)."""
    out = {}
    for k, shape in shapes(sc).items():
        if k.startswith((LAW, FILTERS)) and entry_count(k, shape) is not None:
            out[k] = Address(k, k, None, tuple(shape))
    return out


# --- values of a name in a scenario (batched or not) ------------------------------------------

def _one_run_shape(tree, rel, v):
    """One run's shape of the leaf value ``v`` at ``rel`` in ``tree``: less the batch axes of
    a scenario, or of a group with a numeric shape table (its :class:`~jaxvs.Gains`)."""
    if hasattr(tree, "q0"):
        return np.shape(v)[batch_ndim(tree):]
    *path, field = rel.split(".")
    owner = _get(tree, ".".join(path)) if path else tree
    want = getattr(type(owner), "SHAPES", {}).get(field, ())
    if all(isinstance(d, int) for d in want):
        return np.shape(v)[np.ndim(v) - len(want):]
    return np.shape(v)


def _within(tree, field):
    """``field`` relative to ``tree``: itself for a scenario, ``"b0"`` for ``"gains.b0"`` in
    the scenario's :class:`~jaxvs.Gains` (the tree has the group's fields, not the group)."""
    head, _, rest = field.partition(".")
    if rest and not hasattr(tree, head) and hasattr(tree, rest.split(".")[0]):
        return rest
    return field


def get_value(tree, name: str):
    """The value of ``name`` in ``tree`` (a scenario, batched or not, or its
    :class:`~jaxvs.Gains` for the filters' gains): the field, or with an
    index entry ``i`` of a vector leaf (``[..., i]``) or diagonal entry ``i`` of a matrix
    gain (``[..., i, i]``), leading batch axes kept."""
    field, i = split(name)
    rel = _within(tree, field)
    v = _get(tree, rel)
    if i is None:
        return v
    return v[..., i, i] if is_diagonal(field, _one_run_shape(tree, rel, v)) else v[..., i]


def set_value(tree, name: str, value):
    """A copy of ``tree`` with ``name`` (as :func:`get_value`) replaced by ``value``: a whole
    field, or one entry of a vector leaf or of a matrix gain's diagonal (NumPy leaves are
    copied to float64; JAX arrays, also traced ones, by ``.at[...].set``)."""
    field, i = split(name)
    rel = _within(tree, field)
    if i is None:
        return _set(tree, rel, value)
    old = _get(tree, rel)
    diag = is_diagonal(field, _one_run_shape(tree, rel, old))
    ix = (Ellipsis, i, i) if diag else (Ellipsis, i)
    if isinstance(old, jax.Array):
        new = old.at[ix].set(value)
    else:
        new = np.array(old, np.float64)
        new[ix] = value
    return _set(tree, rel, new)


def put(old, v, addr: Address):
    """A float64 copy of the batched leaf ``old`` (``(runs, *addr.shape)``) with the values ``v``
    (runs,) put where ``addr`` points: ``v`` itself for a scalar, its entry (a matrix gain's
    diagonal entry), or every entry (a matrix gain: ``v`` times the identity)."""
    v = np.asarray(v, np.float64)
    if not addr.shape:
        return v.copy()
    a = np.array(old, np.float64)
    if addr.entry is not None:
        i = addr.entry
        a[(slice(None), i, i) if addr.diagonal else (slice(None), i)] = v
        return a
    if addr.diagonal:
        return v[:, None, None] * np.eye(a.shape[-1])
    return np.repeat(v[:, None], a.shape[-1], 1)


def diagonal(tree, name: str):
    """The diagonal of the matrix gain ``name`` or the leaf itself (vectors, scalars), NumPy
    float64, leading batch axes kept."""
    field, _ = split(name)
    rel = _within(tree, field)
    g = np.asarray(_get(tree, rel), np.float64)
    if is_diagonal(field, _one_run_shape(tree, rel, g)):
        return np.diagonal(g, axis1=-2, axis2=-1)
    return g


def set_diagonal(tree, name: str, values):
    """``tree`` (NumPy leaves, any leading batch axes) with the diagonal of the matrix gain
    ``name`` (or a vector or scalar leaf) replaced by ``values`` (..., k), broadcast;
    off-diagonal entries kept. A scalar takes ``values`` of its batch shape or with a
    trailing axis of size 1 (the tuner's form). Raises ``ValueError`` when ``values`` do not
    broadcast."""
    field, _ = split(name)
    rel = _within(tree, field)
    g = np.array(_get(tree, rel), np.float64)
    shape = _one_run_shape(tree, rel, g)
    v = np.asarray(values, np.float64)
    if not shape and v.ndim == g.ndim + 1 and v.shape[-1] == 1:
        v = v[..., 0]
    diag = is_diagonal(field, shape)
    v = np.broadcast_to(v, g.shape[:g.ndim - diag])
    if diag:
        k = np.arange(g.shape[-1])
        g[..., k, k] = v
    else:
        g = v.copy()
    return _set(tree, rel, g)
