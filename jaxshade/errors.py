"""Exceptions raised by jaxshade. Every message names the offending input."""
from __future__ import annotations

__all__ = ["SceneError", "OptionError", "CapacityWarning", "CompileLimitError"]


class SceneError(ValueError):
    """A scene input is malformed: wrong shape or dtype, out-of-range index, NaN/Inf, ..."""


class OptionError(ValueError):
    """An unknown or inconsistent option (shader, terms, coverage mode, ...)."""


class CapacityWarning(RuntimeWarning):
    """A static raster capacity (from a user-supplied plan) was exceeded under ``jit``.

    Fragments beyond the capacity were dropped from that image; the warning
    names the bucket and the counts. Re-plan with more headroom.
    """


class CompileLimitError(RuntimeError):
    """This process is near a limit that compiling more programs would cross (Linux's memory-mapping limit,
    ``vm.max_map_count``): XLA would fail inside its compiler ("LLVM compilation error: Cannot allocate
    memory") and the process would die. The message says what to do: start a fresh process (one per mesh),
    or raise the limit."""
