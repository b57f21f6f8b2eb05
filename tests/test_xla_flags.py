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


def test_flag_appended_to_existing_flags_on_a_measured_jaxlib_only():
    """In a fresh process: appended after the user's flags on the jaxlib versions it was measured on,
    left alone on any other (XLA aborts on flags it does not know)."""
    user = "--xla_force_host_platform_device_count=2"
    v = _xla_flags._jaxlib_version()
    measured = v is not None and _xla_flags.TESTED_JAXLIB[0] <= v < _xla_flags.TESTED_JAXLIB[1]
    expected = f"True '{user} {_xla_flags.FLAG}'" if measured else f"False '{user}'"
    assert probe({"XLA_FLAGS": user}) == expected


@pytest.mark.parametrize("version, applied", [((0, 10), True), ((0, 9), False), ((0, 11), False), (None, False)])
def test_version_gate(monkeypatch, version, applied):
    """The gate itself, whatever jaxlib is installed: only measured versions get the flag."""
    monkeypatch.setattr(_xla_flags, "_jaxlib_version", lambda: version)
    monkeypatch.setattr(_xla_flags, "_backend_started", lambda: False)
    monkeypatch.delenv("JAXSHADE_XLA_DEFAULTS", raising=False)
    monkeypatch.setenv("XLA_FLAGS", "--xla_force_host_platform_device_count=2")
    assert _xla_flags.apply() is applied
    assert (_xla_flags.FLAG in os.environ["XLA_FLAGS"]) is applied


def test_user_setting_wins_and_opt_out():
    assert probe({"XLA_FLAGS": "--xla_cpu_experimental_ynn_fusion_type=reduce"}) == \
        "False '--xla_cpu_experimental_ynn_fusion_type=reduce'"
    assert probe({"JAXSHADE_XLA_DEFAULTS": "0"}) == "False None"


def test_not_applied_after_the_backend_started():
    code = "import jax; jax.numpy.ones(2).sum().block_until_ready(); " + PROBE.replace("import os, jaxshade; ", "import os, jaxshade; ")
    assert probe({}, code).startswith("False")
