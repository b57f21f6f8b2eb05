"""Immutable dataclass pytrees whose static fields stay out of the traced leaves."""
from __future__ import annotations

import dataclasses

import jax

__all__ = ["pytree_dataclass"]


def _replace(self, **changes):
    """A copy with the named fields changed (through the constructor, so its checks run again)."""
    return dataclasses.replace(self, **changes)


def pytree_dataclass(cls=None, *, static: tuple[str, ...] = ()):
    """Make ``cls`` a frozen dataclass registered as a pytree.

    Fields named in ``static`` are auxiliary data (hashable, part of the jit
    key); all others are leaves. Unflattening bypasses ``__init__`` and
    ``__post_init__``, so constructors may convert and check their arguments
    without breaking JAX transformations, which rebuild nodes from arbitrary
    leaf objects.

    Every such class gets ``obj.replace(**changes)``: a copy with the named
    fields changed, built (and so checked) by the constructor, as
    :func:`dataclasses.replace` does.
    """

    def wrap(cls):
        cls = dataclasses.dataclass(frozen=True)(cls)
        names = [f.name for f in dataclasses.fields(cls)]
        data = tuple(n for n in names if n not in static)
        unknown = set(static) - set(names)
        if unknown:
            raise TypeError(f"{cls.__name__}: static fields {sorted(unknown)} are not fields")

        def flatten_with_keys(obj):
            children = [(jax.tree_util.GetAttrKey(n), getattr(obj, n)) for n in data]
            return children, tuple(getattr(obj, n) for n in static)

        def unflatten(aux, children):
            obj = object.__new__(cls)
            for n, v in zip(data, children):
                object.__setattr__(obj, n, v)
            for n, v in zip(static, aux):
                object.__setattr__(obj, n, v)
            return obj

        def flatten(obj):
            return [getattr(obj, n) for n in data], tuple(getattr(obj, n) for n in static)

        jax.tree_util.register_pytree_with_keys(cls, flatten_with_keys, unflatten, flatten)
        if "replace" not in cls.__dict__:
            cls.replace = _replace
        return cls

    return wrap if cls is None else wrap(cls)
