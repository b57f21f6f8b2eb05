"""Two jax.distributed processes on 127.0.0.1 (gloo CPU collectives) give the single-process results.

``jaxshade fit-batch --distributed`` under the local launcher
(:func:`jaxshade.batch.launch_local`): each process fits its round-robin
share with the same program shapes as the single-process run, process 0
gathers every record (a collective allgather) into summary.json.
"""
from __future__ import annotations

import json
import os

import batchutil as U

from fitting.batch_cli import comparable
from jaxshade.batch import launch_local


def test_two_processes_equal_one(tmp_path):
    out = str(tmp_path / "out")
    rc = launch_local(2, U.cli("fit-batch", U.problem_folder(U.PROBLEMS), "--out", out, "--distributed",
                               *U.FIT_ARGS), env=U.env(), timeout=300)
    assert rc == 0
    ref = U.reference_results()
    with open(os.path.join(out, "summary.json")) as f:
        gathered = json.load(f)["results"]
    assert sorted(r["name"] for r in gathered) == sorted(ref)
    by_process = {}
    for rec in gathered:
        by_process.setdefault(rec["process"], []).append(rec["name"])
        with open(os.path.join(out, f"{rec['name']}.json")) as f:
            assert comparable(json.load(f)) == comparable(rec) == ref[rec["name"]], rec["name"]
    assert sorted(by_process) == [0, 1] and by_process[1] == ["p001", "p003", "p005"]  # round robin shares
