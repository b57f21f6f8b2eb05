"""A cache keyed by the identity of a pytree's array leaves."""
from __future__ import annotations

import jax

__all__ = ["IdentityCache"]


class IdentityCache:
    """A small LRU keyed by the identity of a pytree's array leaves.

    JAX arrays are immutable, so the same leaf objects mean the same values;
    the cache keeps the leaves alive so their ids cannot be reused. Used to
    validate and plan a scene once when it is rendered repeatedly.
    """

    def __init__(self, size: int = 16):
        self.size, self.items = size, {}

    def get(self, tree, extra, compute):
        leaves = jax.tree_util.tree_leaves(tree)
        key = (jax.tree_util.tree_structure(tree), tuple(id(x) for x in leaves), extra)
        hit = self.items.pop(key, None)
        if hit is None:
            hit = (leaves, compute())
        self.items[key] = hit
        while len(self.items) > self.size:
            self.items.pop(next(iter(self.items)))
        return hit[1]
