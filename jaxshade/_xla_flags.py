"""XLA:CPU settings that jaxshade applies at import (before JAX starts its backend).

jaxlib 0.10 hands small reductions to its YNNPACK fusions by default. A
renderer's backward pass is full of them: every ``[L, Q]`` per-light
quantity computed from ``[Q]`` per-fragment values is reduced back over the L
lights, and the YNN reduction kernels turn that into loops that recompute
the fused expression (measured: the backward of normalized light directions
for 131k fragments and 3 lights, 13 ms -> 1.9 ms; soft forward+backward of
the cat scene at 256 x 256, 204 ms -> 84 ms wall; the hard 80k-triangle
render at 512 x 512, 47 ms -> 40 ms). ``--xla_cpu_experimental_ynn_fusion_type=``
(empty: no YNN fusions) makes XLA generate those loops itself.

The flag is appended to ``XLA_FLAGS`` only when all of these hold:

* the environment variable ``JAXSHADE_XLA_DEFAULTS`` is not ``0``;
* ``XLA_FLAGS`` does not already mention the flag (the user's setting wins);
* the installed jaxlib is a version the flag was measured on (0.10.x), since
  XLA aborts on flags it does not know;
* no JAX backend has been initialized yet (XLA reads ``XLA_FLAGS`` once, when
  the first computation starts; importing jaxshade first is enough).

It affects the whole process (every JAX computation on the CPU), which is why
it is documented in the README and can be switched off. Child processes inherit
``XLA_FLAGS``: one that runs a different jaxlib (which may not know the flag and
then aborts) should get an environment without it (``benchmarks/peers/run_all.py``
does this for the peer renderers).
"""
from __future__ import annotations

import os

FLAG = "--xla_cpu_experimental_ynn_fusion_type="
TESTED_JAXLIB = ((0, 10), (0, 11))  # [lower, upper) of the (major, minor) versions measured


def _jaxlib_version():
    try:
        from importlib.metadata import version

        parts = version("jaxlib").split(".")
        return int(parts[0]), int(parts[1])
    except Exception:  # noqa: BLE001 - unknown layout: do not touch the flags
        return None


def _backend_started() -> bool:
    try:
        from jax._src import xla_bridge

        return bool(getattr(xla_bridge, "_backends", {}))
    except Exception:  # noqa: BLE001
        return True  # cannot tell: assume it has, and leave the flags alone


def apply() -> bool:
    """Append :data:`FLAG` to ``XLA_FLAGS`` when the conditions above hold. Returns whether it did."""
    if os.environ.get("JAXSHADE_XLA_DEFAULTS", "1") == "0":
        return False
    current = os.environ.get("XLA_FLAGS", "")
    if FLAG.rstrip("=") in current:
        return False
    v = _jaxlib_version()
    if v is None or not (TESTED_JAXLIB[0] <= v < TESTED_JAXLIB[1]):
        return False
    if _backend_started():
        return False
    os.environ["XLA_FLAGS"] = (current + " " + FLAG).strip()
    return True


APPLIED = apply()
