"""The XLA:CPU setting applied at import (jaxshade/_xla_flags.py): on by default, user settings win, opt-out works."""
from __future__ import annotations

import os
import subprocess
import sys

import pytest

from jaxshade import _xla_flags

PROBE = "import os, jaxshade; print(jaxshade._xla_flags.APPLIED, repr(os.environ.get('XLA_FLAGS')))"


def probe(env_update, code=PROBE):
    env = {k: v for k, v in os.environ.items() if k not in ("XLA_FLAGS", "JAXSHADE_XLA_DEFAULTS")}
    env.update(env_update)
    out = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, timeout=120, check=True)
    return out.stdout.strip()


needs_tested_jaxlib = pytest.mark.skipif(
    not (_xla_flags.TESTED_JAXLIB[0] <= (_xla_flags._jaxlib_version() or (0, 0)) < _xla_flags.TESTED_JAXLIB[1]),
    reason=f"jaxshade applies its XLA:CPU flag only on the jaxlib versions it was measured on "
           f"({_xla_flags.TESTED_JAXLIB[0]} <= version < {_xla_flags.TESTED_JAXLIB[1]}); installed: "
           f"{_xla_flags._jaxlib_version()}")


@needs_tested_jaxlib
def test_flag_appended_to_existing_flags():
    assert probe({"XLA_FLAGS": "--xla_force_host_platform_device_count=2"}) == \
        f"True '--xla_force_host_platform_device_count=2 {_xla_flags.FLAG}'"


def test_user_setting_wins_and_opt_out():
    assert probe({"XLA_FLAGS": "--xla_cpu_experimental_ynn_fusion_type=reduce"}) == \
        "False '--xla_cpu_experimental_ynn_fusion_type=reduce'"
    assert probe({"JAXSHADE_XLA_DEFAULTS": "0"}) == "False None"


def test_not_applied_after_the_backend_started():
    code = "import jax; jax.numpy.ones(2).sum().block_until_ready(); " + PROBE.replace("import os, jaxshade; ", "import os, jaxshade; ")
    assert probe({}, code).startswith("False")
