"""Sum up a compile profile of the test suite: where the suite's time goes, by file and by test.

    JAXSHADE_TEST_PROFILE=/tmp/prof.tsv make test      # conftest appends one line per test
    python tests/profile_report.py /tmp/prof.tsv [--top 25]

Columns of the profile (tab-separated): test id, wall seconds, XLA backend-compile seconds, programs compiled,
trace + lowering seconds, programs loaded from the persistent compilation cache.
"""
from __future__ import annotations

import argparse
import collections


def read(path: str) -> list[tuple[str, float, float, int, float, int]]:
    rows = []
    with open(path) as f:
        for line in f:
            test, wall, comp, progs, trace, loads = line.rstrip("\n").split("\t")
            rows.append((test, float(wall), float(comp), int(progs), float(trace), int(loads)))
    return rows


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("profile")
    ap.add_argument("--top", type=int, default=25, help="slowest tests to list (default 25)")
    args = ap.parse_args(argv)
    rows = read(args.profile)
    files = collections.defaultdict(lambda: [0.0, 0.0, 0, 0.0, 0])
    for test, *vals in rows:
        acc = files[test.split("::")[0]]
        for k, v in enumerate(vals):
            acc[k] += v
    head = f"{'':60s} {'wall s':>8s} {'compile s':>9s} {'programs':>8s} {'trace s':>8s} {'loaded':>6s}"
    print(head)
    for name, (w, c, n, t, lo) in sorted(files.items(), key=lambda kv: -kv[1][0]):
        print(f"{name:60s} {w:8.1f} {c:9.1f} {n:8d} {t:8.1f} {lo:6d}")
    tot = [sum(v[k] for v in files.values()) for k in range(5)]
    print(f"{'all ' + str(len(rows)) + ' tests':60s} {tot[0]:8.1f} {tot[1]:9.1f} {tot[2]:8d} {tot[3]:8.1f} {tot[4]:6d}")
    print(f"\nslowest {args.top} tests")
    for test, w, c, n, _trace, _loads in sorted(rows, key=lambda r: -r[1])[:args.top]:
        print(f"{test[:100]:100s} {w:6.1f} s, compile {c:5.1f} s in {n} programs")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
