"""Field addressing: every array leaf of a :class:`~jaxvs.Scenario` by its dotted name, in one
module (used by validation, study axes, uncertainty models, the tuner and the sensitivity
study).

A name is ``a.b.c`` (the attribute path from the scenario: ``plant.m1``, ``sensor.latency``,
``controller.K``, a user law's ``controller.Kp``) with an optional entry ``[i]`` (``q0[1]``,
``plant.m[2]``, ``controller.K[1]`` a diagonal entry of a matrix gain). Older names keep
working (:data:`ALIASES`): ``gains.K``, ``gains.Lambda``, ``gains.Gamma``, ``gains.L`` and
``theta_hat0`` name the paper's law's leaves ``controller.*``; the gains' short names ``K``,
``Lambda``, ``Gamma``, ``L`` (the law's) and ``Mm``, ``Bb``, ``Kk``, ``b0``, ``b1`` (the
filters') name them too.

Shapes are declared by each kind (a class attribute ``SHAPES``: ``{field: shape}`` with the
symbols ``"n"`` joints, ``"p"`` parameters, ``"m"`` feature points; unlisted fields are
scalars); a class without the table (a user's law) has the shapes of its own leaves, less the
scenario's batch axes.
"""

from __future__ import annotations

import dataclasses
import re

import numpy as np

#: older names of leaves, and the gains' short names: name -> dotted name
ALIASES = {"gains.Lambda": "controller.Lambda", "gains.K": "controller.K",
           "gains.Gamma": "controller.Gamma", "gains.L": "controller.L",
           "theta_hat0": "controller.theta_hat0",
           "Lambda": "controller.Lambda", "K": "controller.K", "Gamma": "controller.Gamma",
           "L": "controller.L", "Mm": "gains.Mm", "Bb": "gains.Bb", "Kk": "gains.Kk",
           "b0": "gains.b0", "b1": "gains.b1"}

_NAME_RE = re.compile(r"^([A-Za-z_][\w.]*?)(?:\[(\d+)\])?$")


def canonical(name: str) -> str:
    """The dotted name a name or alias stands for (no entry): ``"gains.K"`` → ``"controller.K"``."""
    return ALIASES.get(name, name)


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
    kinds' ``SHAPES`` tables; a class without one: its leaves' shapes less the batch axes)."""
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
    obj = sc
    for part in canonical(name).split("."):
        obj = getattr(obj, part)
    return obj


def set_leaf(sc, name: str, value):
    """``sc`` with the leaf ``name`` (dotted, aliases resolved) replaced by ``value``."""
    parts = canonical(name).split(".")

    def go(obj, ps):
        if len(ps) == 1:
            return obj.replace(**{ps[0]: value})
        return obj.replace(**{ps[0]: go(getattr(obj, ps[0]), ps[1:])})

    return go(sc, parts)
