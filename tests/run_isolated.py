"""Run the test suite one file per fresh interpreter (``make test``, ``make test-slow``).

    python tests/run_isolated.py [pytest options...]      # e.g. -m slow

Why: in one long pytest process XLA:CPU crashed (a segmentation fault or an abort inside its compiler or
executable serialization) a fifth of the way through the suite, at tests that pass when their file runs
alone; a fresh interpreter per file keeps every file's compiled programs and JAX state to itself. Each
file's output streams as it runs; the last line sums them up ("N passed, N failed, N skipped, N errors")
and the exit status is 0 only when no file failed (pytest's "no tests collected" counts as success,
since a file may hold only tests of the other tier). ``JAXSHADE_TEST_JOBS`` files run at a time
(default 2: XLA compiles on one core, so two files keep a 2-core machine busy).

``JAXSHADE_TEST_CACHE=1`` lets the files share one persistent compilation cache (JAX's own, every program
stored whatever its compile time), so that a program several files compile is compiled by the first and
loaded by the others: in ``$JAX_COMPILATION_CACHE_DIR`` when the caller sets one, else in a fresh temporary
directory removed at the end (every program is still compiled, and run, once per run). It is off by default
because it buys nothing measurable: on 2026-12-24 (2-core machine, a fast hour) the default tier took 512 s
with it and 507 s without; the files' programs are their own (a compile profile, ``JAXSHADE_TEST_PROFILE``
in ``conftest.py``, counted 73 loads against 656 compiles in the 247 tests of the 15 files it profiled),
and the backend compile of the programs that are not shared is three quarters of the suite's time.
"""
from __future__ import annotations

import glob
import os
import re
import shutil
import subprocess
import sys
import tempfile
import time

HERE = os.path.dirname(os.path.abspath(__file__))
COUNTS = ("passed", "failed", "skipped", "errors", "error", "deselected", "xfailed", "xpassed")


def summary_counts(text: str) -> dict:
    """{word: count} from pytest's closing line (the last line holding "N passed" or "N failed" etc.)."""
    out = {}
    for line in reversed(text.strip().splitlines()):
        found = re.findall(r"(\d+) (" + "|".join(COUNTS) + r")\b", line)
        if found:
            for n, word in found:
                word = "errors" if word == "error" else word
                out[word] = out.get(word, 0) + int(n)
            break
    return out


def run_file(name: str, argv: list[str], env: dict):
    """(name, exit status, output, counts, seconds) of one file's pytest run in a fresh interpreter."""
    t = time.perf_counter()
    p = subprocess.run([sys.executable, "-m", "pytest", "-q", "-p", "no:cacheprovider", *argv, name],
                       cwd=os.path.dirname(HERE), capture_output=True, text=True, env=env)
    return name, p.returncode, p.stdout + p.stderr, summary_counts(p.stdout), time.perf_counter() - t


def shared_cache_env() -> tuple[dict, str | None]:
    """(environment of the test processes, a temporary cache directory to remove at the end or None)."""
    env = dict(os.environ)
    if env.get("JAXSHADE_TEST_CACHE", "0") != "1":
        return env, None
    made = None
    if not env.get("JAX_COMPILATION_CACHE_DIR"):
        made = env["JAX_COMPILATION_CACHE_DIR"] = tempfile.mkdtemp(prefix="jaxshade-test-xla-")
    env.setdefault("JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS", "0")
    env.setdefault("JAX_PERSISTENT_CACHE_MIN_ENTRY_SIZE_BYTES", "0")
    return env, made


def _cache_summary(path: str | None) -> str:
    if not path or not os.path.isdir(path):
        return "shared compilation cache: none written"
    names = os.listdir(path)
    size = sum(os.path.getsize(os.path.join(path, n)) for n in names if os.path.isfile(os.path.join(path, n)))
    return f"shared compilation cache: {len(names)} entries, {size / 2**20:.0f} MiB"


def main(argv: list[str]) -> int:
    jobs = int(os.environ.get("JAXSHADE_TEST_JOBS", "2"))  # two files at a time: XLA compiles on one core
    files = [os.path.relpath(f, os.path.dirname(HERE)) for f in sorted(glob.glob(os.path.join(HERE, "test_*.py")))]
    env, made = shared_cache_env()
    total, bad = {}, []
    t0 = time.perf_counter()
    from concurrent.futures import ThreadPoolExecutor

    try:
        with ThreadPoolExecutor(max_workers=max(1, jobs)) as pool:
            for name, rc, text, counts, sec in pool.map(lambda f: run_file(f, argv, env), files):
                for k, v in counts.items():
                    total[k] = total.get(k, 0) + v
                ok = rc in (0, 5)  # 5: no tests collected (all of the other tier)
                if not ok:
                    bad.append(name)
                    if not (counts.get("failed") or counts.get("errors")):  # a crash: count the file once
                        total["failed"] = total.get("failed", 0) + 1
                    print(text, flush=True)
                print(f"{name}: {', '.join(f'{v} {k}' for k, v in counts.items()) or 'no tests'} ({sec:.0f} s)"
                      f"{'' if ok else f'  FAILED (exit {rc})'}", flush=True)
    finally:
        if env.get("JAXSHADE_TEST_CACHE", "0") == "1":
            print(_cache_summary(env.get("JAX_COMPILATION_CACHE_DIR")), flush=True)
        if made:
            shutil.rmtree(made, ignore_errors=True)
    print(f"files with failures: {', '.join(bad)}" if bad else "every file passed", flush=True)
    print(f"total time {time.perf_counter() - t0:.0f} s", flush=True)
    line = f"{total.get('passed', 0)} passed, {total.get('failed', 0)} failed"
    if total.get("skipped"):
        line += f", {total['skipped']} skipped"
    if total.get("errors"):
        line += f", {total['errors']} errors"
    print(line, flush=True)
    return 1 if bad else 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
