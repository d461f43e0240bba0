"""Frozen dataclass pytrees: array leaves are data, fields marked static are program choices."""

from __future__ import annotations

import dataclasses

import jax
import numpy as np


def static_field(**kwargs):
    """A dataclass field that is part of the program (treedef), not an array leaf."""
    return dataclasses.field(metadata={"static": True}, **kwargs)


def pytree_dataclass(cls):
    """Make ``cls`` a frozen dataclass registered as a pytree with a ``.replace`` method.

    Fields created with :func:`static_field` are metadata (hashable, change the compiled
    program); every other field is a child (array leaf or nested pytree). Idempotent: a class
    that is already one (a subclass of :class:`Module`, or decorated twice) is returned as is.
    """
    if cls.__dict__.get("_jaxvs_pytree"):
        return cls
    for name, value in list(cls.__dict__.items()):  # a NumPy or list default: a fresh copy
        if name in cls.__dict__.get("__annotations__", {}) and isinstance(
                value, (np.ndarray, list)):
            setattr(cls, name, array_field(value))
    cls = dataclasses.dataclass(frozen=True)(cls)
    data, meta = [], []
    for f in dataclasses.fields(cls):
        (meta if f.metadata.get("static") else data).append(f.name)
    jax.tree_util.register_dataclass(cls, data_fields=data, meta_fields=meta)
    cls._jaxvs_pytree = True

    if "replace" not in cls.__dict__:
        def replace(self, **changes):
            """A copy with the named fields changed (``dataclasses.replace``)."""
            return dataclasses.replace(self, **changes)

        cls.replace = replace
    return cls


class Module:
    """Base of the objects a user subclasses (a controller): every subclass becomes a frozen
    dataclass pytree when it is defined (:func:`pytree_dataclass`), as an ``equinox.Module``
    does, so ``class MyLaw(jaxvs.Controller): Kp: float = 10.0`` needs no decorator. Its
    fields are array leaves unless made with :func:`static_field`; a NumPy or list default
    becomes a fresh float64 array per instance, and so does a list given to the constructor
    (``MyLaw(Kp=[1.0, 2.0])``; a tuple stays a tuple of leaves)."""

    def __init_subclass__(cls, **kwargs):
        super().__init_subclass__(**kwargs)
        pytree_dataclass(cls)

    def __post_init__(self):
        for f in dataclasses.fields(self):
            v = getattr(self, f.name)
            if isinstance(v, list) and not f.metadata.get("static"):
                try:
                    object.__setattr__(self, f.name, np.array(v, dtype=np.float64))
                except (TypeError, ValueError):
                    pass  # not numbers: the scenario's validation names the field


def array_field(value):
    """A dataclass field whose default is a fresh float64 NumPy array of ``value``."""
    return dataclasses.field(default_factory=lambda: np.array(value, dtype=np.float64))


def components(a, rank):
    """The scalar entries of the trailing ``rank`` axes of ``a`` as nested tuples, so that
    ``components(a, 2)[i][j]`` is ``a[..., i, j]`` (``rank = 0`` returns ``a``). Under ``vmap``
    each entry is one contiguous vector of the batch."""
    if rank == 0:
        return a
    return tuple(components(a[(Ellipsis, i) + (slice(None),) * (rank - 1)], rank - 1)
                 for i in range(a.shape[a.ndim - rank]))


def pairs(v):
    """The components of the trailing axis of ``v`` as a tuple (``v[..., i]``): the loop's
    form of a vector leaf."""
    return tuple(v[..., i] for i in range(np.shape(v)[-1]))
