"""Progress bars of the fits: one place that decides whether to show them and keeps their totals right.

``progress`` options everywhere: ``None`` (default) shows a bar only when its
stream (stderr, where tqdm writes) is a terminal or a Jupyter kernel's output,
so logs of batch jobs get no carriage-return updates; ``True`` forces a bar,
``False`` never shows one. tqdm is optional: without it there is no bar.
"""
from __future__ import annotations

import argparse
import sys

__all__ = ["wants_progress", "progress_bar", "FitProgress", "add_progress_flag"]


def wants_progress(progress) -> bool:
    """Resolve a ``progress`` option (None: auto, True, False) for bars written to ``sys.stderr``."""
    if progress is None:
        stream = sys.stderr
        interactive = getattr(stream, "isatty", lambda: False)()
        notebook = type(stream).__module__.startswith("ipykernel")
        return bool(interactive or notebook)
    if isinstance(progress, bool):
        return progress
    raise TypeError(f"progress must be None (auto), True or False, got {progress!r}")


def add_progress_flag(group) -> None:
    """``--progress`` / ``--no-progress`` on an argparse group; ``args.progress`` is None (auto) unless given."""
    group.add_argument("--progress", action=argparse.BooleanOptionalAction, default=None,
                       help="progress bar (default: only when stderr is a terminal)")


def progress_bar(total: int, *, desc: str, unit: str, progress=None, leave: bool = False):
    """A tqdm bar of ``total`` steps, or None (not wanted, or tqdm missing)."""
    if not wants_progress(progress):
        return None
    try:
        from tqdm.auto import tqdm
    except ImportError:  # tqdm is optional (the viz / test extras)
        return None
    return tqdm(total=total, desc=desc, unit=unit, leave=leave)


class FitProgress:
    """The bar of one fit: ``steps`` Adam steps, then Gauss-Newton iterations of each refined candidate.

    The total starts at ``steps + refine`` (one candidate, every iteration); each further candidate
    adds ``refine`` when its first iteration arrives, and :meth:`close` sets the total to the steps
    done (a refinement that converged early), so the bar never runs past its total and ends full.
    """

    def __init__(self, steps: int, refine: int, progress=None):
        self.refine = int(refine)
        self.bar = progress_bar(int(steps) + self.refine, desc="fit", unit="step", progress=progress)
        self.n = 0
        self.total = int(steps) + self.refine
        self._last_refine = None

    def step(self, phase: str, index: int, loss: float) -> None:
        """One finished step (``phase`` "adam" or "refine", ``index`` within the phase or candidate)."""
        if phase == "refine":
            if self._last_refine is not None and index <= self._last_refine:  # a further candidate
                self._grow(self.refine)
            self._last_refine = index
        self.n += 1
        if self.n > self.total:  # more refinement rounds than foreseen: never past the end
            self._grow(self.n - self.total)
        if self.bar is not None:
            self.bar.update(1)
            self.bar.set_postfix(loss=f"{loss:.3e}", phase=phase)

    def _grow(self, k: int) -> None:
        self.total += k
        if self.bar is not None:
            self.bar.total = self.total
            self.bar.refresh()

    def close(self) -> None:
        self.total = self.n
        if self.bar is not None:
            self.bar.total = self.n
            self.bar.refresh()
            self.bar.close()
