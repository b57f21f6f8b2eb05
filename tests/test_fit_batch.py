"""fitting.batch / jaxshade fit-batch: batched fits equal single fits; stop, errors; kill and resume.

Compile budget: 16 x 16 problems of one shape class (icosphere, one view, one
light, starts == keep); the batch programs (Adam step, Jacobian) have batch
size 2 and compile once; the command-line runs are subprocesses sharing a
persistent compilation cache (tests/batchutil.py), Adam only.
"""
from __future__ import annotations

import json
import os
import signal
import subprocess
import time

import batchutil as U
import numpy as np
import pytest

import fitting
from fitting import batch as FB
from fitting import batch_cli as BC
from jaxshade import SceneError


@pytest.fixture(scope="module")
def kwargs():
    return [BC.read_problem(p)["kwargs"] for p in BC.discover(U.problem_folder(U.PROBLEMS))]


def _params(res):
    return np.concatenate([np.ravel(v) for v in res.physical.values()]).astype(np.float64)


def test_fit_batch_equals_fit_per_problem(kwargs):
    two = kwargs[:2]
    seen = []
    before = dict(FB.BATCH_TRACE_COUNTS)
    res = FB.fit_batch(two, progress=False, on_result=lambda i, r: seen.append(i), **U.FIT_OPTIONS)
    assert sorted(seen) == [0, 1]
    # at most one trace per step kind for the whole batch (pad_to="pixels": 16 x 16 samples per view; an
    # earlier test of the session may have traced the same shapes already)
    assert all(0 <= FB.BATCH_TRACE_COUNTS[k] - before[k] <= 1 for k in before), (before, FB.BATCH_TRACE_COUNTS)
    for kw, r in zip(two, res):
        single = fitting.fit(**kw, progress=False, pad_to=256, **U.FIT_OPTIONS)
        assert r.report is not None and not r.interrupted and r.iterations > 0
        # tolerance: summation order of the vmapped program (float32); both reach the truth to ~1e-5
        np.testing.assert_allclose(_params(r), _params(single), rtol=1e-4, atol=1e-6)
        assert r.report.success() and r.loss < 1e-10


def test_fit_batch_errors_and_stop(kwargs):
    bad = dict(kwargs[0], targets=np.zeros((8, 8, 3)))  # wrong size: this problem's error, not the batch's
    done, polls = [], []

    def stop():  # stop at the third round, long before the fits end (16 Adam steps + refinement)
        polls.append(len(done))
        return len(polls) == 3

    before = dict(FB.BATCH_TRACE_COUNTS)
    res = FB.fit_batch([kwargs[0], bad, kwargs[1]], progress=False, errors="return", batch_size=2,
                       on_result=lambda i, r: done.append(i), should_stop=stop, **U.FIT_OPTIONS)
    assert isinstance(res[1], SceneError) and "8x8 pixels" in str(res[1])
    # should_stop acted: polled three times, then the unfinished fits were dropped (no result, no callback)
    assert len(polls) == 3 and res[0] is None and res[2] is None and done == [1], (polls, done, res)
    # the shapes of the test above (batch 2): traced at most once per session
    assert all(FB.BATCH_TRACE_COUNTS[k] - before[k] <= 1 for k in before)
    with pytest.raises(SceneError):
        FB.fit_batch([bad], progress=False, **U.FIT_OPTIONS)


def test_problem_format_round_trip(tmp_path, kwargs):
    kw = kwargs[0]
    path = BC.write_problem(str(tmp_path / "p"), kw["scene"], kw["cameras"], kw["targets"], truth=kw["truth"],
                            options={"seed": 3})
    back = BC.read_problem(str(tmp_path / "p"))
    assert back["name"] == "p" and back["kwargs"]["seed"] == 3 and BC.discover(path) == [path]
    got = back["kwargs"]
    for a, b in ((kw["scene"].mesh.verts, got["scene"].mesh.verts), (kw["targets"][0], got["targets"][0]),
                 (kw["cameras"][0].eye, got["cameras"][0].eye), (kw["truth"].kd, got["truth"].kd)):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    assert back["kwargs"]["cameras"][0].resolution == kw["cameras"][0].resolution
    assert got["cameras"][0].distortion is None and not np.any(np.asarray(got["cameras"][0].principal))
    # a calibrated camera keeps its principal point and distortion
    dt = kw["cameras"][0].focal.dtype
    cal = [c.replace(principal=np.asarray([0.01, -0.02], dt), distortion=np.asarray([-0.1, 0.01], dt))
           for c in kw["cameras"]]
    BC.write_problem(str(tmp_path / "q"), kw["scene"], cal, kw["targets"])
    for c, d in zip(cal, BC.read_problem(str(tmp_path / "q"))["kwargs"]["cameras"]):
        np.testing.assert_array_equal(np.asarray(d.principal), np.asarray(c.principal))
        np.testing.assert_array_equal(np.asarray(d.distortion), np.asarray(c.distortion))


def _snapshot(out):
    snap = {}
    for f in os.listdir(out):
        if f.startswith("p") and f.endswith(".json"):
            p = os.path.join(out, f)
            with open(p, "rb") as fh:
                snap[f] = (fh.read(), os.stat(p).st_mtime_ns)
    return snap


def _interrupted_run(folder, out, sig, wait_for):
    """Start fit-batch, send ``sig`` once ``wait_for`` results exist, return (exit status, stderr)."""
    proc = subprocess.Popen(U.cli("fit-batch", folder, "--out", out, *U.FIT_ARGS,
                                  "--throttle", "1.5"), env=U.env(), stderr=subprocess.PIPE, text=True)
    t0 = time.monotonic()
    while len(_snapshot(out) if os.path.isdir(out) else {}) < wait_for:
        assert proc.poll() is None, proc.communicate()[1]
        assert time.monotonic() - t0 < 240, "no result in time"
        time.sleep(0.05)
    proc.send_signal(sig)
    _, err = proc.communicate(timeout=240)
    return proc.returncode, err


def _done_lines(out):
    with open(os.path.join(out, "fit-batch.log")) as f:
        return [line.split(" done ")[1].split()[0] for line in f if " done " in line]


def test_fit_batch_command_kill_and_resume(tmp_path):
    folder, out = U.problem_folder(U.PROBLEMS), str(tmp_path / "out")
    rc, err = _interrupted_run(folder, out, signal.SIGINT, 1)
    assert rc == 130 and "SIGINT" in err and "rerun the same command" in err, err
    first = _snapshot(out)
    assert 1 <= len(first) < U.PROBLEMS and not any(f.endswith(".tmp") for f in os.listdir(out))
    rc, err = _interrupted_run(folder, out, signal.SIGTERM, len(first) + 1)
    assert rc == 143 and "SIGTERM" in err, err
    second = _snapshot(out)
    assert len(second) < U.PROBLEMS and all(second[f] == first[f] for f in first)  # intact: bytes and mtime
    done = subprocess.run(U.cli("fit-batch", folder, "--out", out, *U.FIT_ARGS), env=U.env(), capture_output=True,
                          text=True, timeout=240)
    assert done.returncode == 0, done.stderr
    assert f"{len(second)} already done" in done.stderr
    final = _snapshot(out)
    assert len(final) == U.PROBLEMS and all(final[f] == second[f] for f in second)
    names = _done_lines(out)
    assert sorted(names) == sorted(f"p{i:03d}" for i in range(U.PROBLEMS)), names  # each computed exactly once
    ref = U.reference_results()
    for _f, (raw, _) in final.items():
        rec = BC.comparable(json.loads(raw))
        assert rec == ref[rec["name"]], rec["name"]  # equal to an uninterrupted run (same program shapes)
    with open(os.path.join(out, "summary.json")) as fh:
        assert len(json.load(fh)["results"]) == U.PROBLEMS
