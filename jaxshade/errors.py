"""Exceptions raised by jaxshade. Every message names the offending input."""
from __future__ import annotations

__all__ = ["SceneError", "OptionError", "CapacityWarning"]


class SceneError(ValueError):
    """A scene input is malformed: wrong shape or dtype, out-of-range index, NaN/Inf, ..."""


class OptionError(ValueError):
    """An unknown or inconsistent option (shader, terms, coverage mode, ...)."""


class CapacityWarning(RuntimeWarning):
    """A static raster capacity (from a user-supplied plan) was exceeded under ``jit``.

    Fragments beyond the capacity were dropped from that image; the warning
    names the bucket and the counts. Re-plan with more headroom.
    """
