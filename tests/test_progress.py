"""Progress bars (fitting._progress): off by default when stderr is not a terminal, forced by True, and totals
that are never overshot and end full."""
from __future__ import annotations

import io
import re
import sys

import pytest

from fitting import _progress as PR


class _Terminal(io.StringIO):
    def isatty(self):
        return True


def test_auto_follows_the_stream(monkeypatch):
    monkeypatch.setattr(sys, "stderr", io.StringIO())  # a log file or pipe
    assert PR.wants_progress(None) is False and PR.progress_bar(5, desc="x", unit="s") is None
    assert PR.wants_progress(True) is True and PR.wants_progress(False) is False
    monkeypatch.setattr(sys, "stderr", _Terminal())
    assert PR.wants_progress(None) is True
    with pytest.raises(TypeError, match="progress must be"):
        PR.wants_progress("yes")


def _frames(text):
    return [(int(a), int(b)) for a, b in re.findall(r"(\d+)/(\d+) ", text)]


def test_fit_totals_with_several_refined_candidates(monkeypatch):
    """10 Adam steps, refine=5: a first candidate converging after 3 iterations, a second using all 5. The bar
    was made for 15 steps and ran to 18/15 ("231step" of 230); now it grows by 5 per further candidate and
    ends at 18/18."""
    log = io.StringIO()
    monkeypatch.setattr(sys, "stderr", log)
    bar = PR.FitProgress(10, 5, progress=True)
    seen = []
    for k in range(10):
        bar.step("adam", k, 1.0)
        seen.append((bar.n, bar.total))
    for candidate in (3, 5):
        for k in range(candidate):
            bar.step("refine", k, 0.5)
            seen.append((bar.n, bar.total))
    bar.close()
    assert all(n <= total for n, total in seen), seen
    assert seen[12] == (13, 15) and seen[13] == (14, 20)  # the second candidate's first iteration adds 5
    assert (bar.n, bar.total) == (18, 18)
    frames = _frames(log.getvalue())
    assert frames and all(n <= total for n, total in frames) and frames[-1] == (18, 18), frames


def test_fit_progress_off_writes_nothing(monkeypatch):
    log = io.StringIO()
    monkeypatch.setattr(sys, "stderr", log)
    bar = PR.FitProgress(3, 2)  # auto, and stderr is not a terminal
    for k in range(3):
        bar.step("adam", k, 1.0)
    bar.close()
    assert log.getvalue() == "" and bar.bar is None and (bar.n, bar.total) == (3, 3)
