"""jaxshade inside someone else's process: no global side effects, per-program XLA:CPU options, backend awareness.

The XLA:CPU options go into each of jaxshade's compiled programs (jaxshade/_jit.py); the fences
(jaxshade/_fence.py) and the read-back of an automatic plan's overflow count happen on the CPU backend
only. Other backends are simulated by replacing the backend query (this machine has no GPU).
"""
from __future__ import annotations

import json
import os
import sys

import batchutil as U
import jax
import jax.extend
import jax.numpy as jnp
import numpy as np
import pytest

import jaxshade as js
from jaxshade import _fence, _jit
from jaxshade._fence import fenced, fenced_derivatives
from jaxshade._jit import program_jit

render_module = sys.modules["jaxshade.render"]

ENV_UNCHANGED = r"""
import json, os, warnings
import jax
before = dict(os.environ)
import jaxshade as js, fitting
from fitting import problems
img = js.render(js.cat_scene((32, 32)))
pb = problems.make_problem(1, family="icosphere", resolution=(24, 24), views=1, num_lights=1)
res = fitting.fit(pb.scene, pb.targets, cameras=pb.cameras, steps=3, starts=2, keep=2, refine=0, progress=False,
                  report=False)
after = dict(os.environ)
print("RESULT " + json.dumps({"changed": sorted(k for k in set(before) | set(after) if before.get(k) != after.get(k)),
                              "finite": bool(jax.numpy.isfinite(img).all()) and bool(res.loss == res.loss)}))
"""


def _result(proc):
    assert proc.returncode == 0, proc.stderr[-3000:]
    return json.loads(proc.stdout.split("RESULT ", 1)[1])


def test_import_render_and_fit_leave_the_environment_unchanged():
    """In a fresh process, after jax: importing jaxshade and fitting, a render and a small fit change no
    environment variable (child processes, e.g. another jaxlib, inherit nothing from jaxshade)."""
    res = _result(U.run_python(ENV_UNCHANGED, XLA_FLAGS="--xla_force_host_platform_device_count=1"))
    assert res == {"changed": [], "finite": True}


# ----------------------------------------------------------------------------- the per-program options
def _reduction_grad():
    """The pattern the option is for: a [L, Q] quantity reduced over L, differentiated."""
    def f(x, y):
        d = x[:, None, :] - y[None, :, :]
        return jnp.sum(d / jnp.sqrt(jnp.sum(d * d, -1, keepdims=True)), axis=0)

    return jax.grad(lambda x, y: jnp.sum(f(x, y) ** 2), argnums=1), (jnp.ones((3, 3)), jnp.ones((4096, 3)))


@pytest.fixture
def defaults_restored():
    yield
    _jit.set_xla_defaults(None)
    _fence.set_fences(None)


def _measured_jaxlib():
    v = _jit._jaxlib_version()
    return v is not None and _jit.TESTED_JAXLIB[0] <= v < _jit.TESTED_JAXLIB[1]


@pytest.mark.skipif(not _measured_jaxlib(), reason="jaxshade adds its XLA:CPU option only on the jaxlib versions it "
                           "was measured on (0.10.x): with this jaxlib no program gets it, so there is no option to "
                           "find in the compiled program")
def test_program_compiled_without_ynn_fusions_and_opt_out(defaults_restored, monkeypatch):
    """The option reaches XLA: the compiled program has no YNN fusion; switched off, it has one again."""
    monkeypatch.delenv("JAXSHADE_XLA_DEFAULTS", raising=False)
    fn, args = _reduction_grad()
    prog = program_jit(fn)
    assert "%ynn_fusion" not in prog.lower(*args).compile().as_text()
    _jit.set_xla_defaults(False)
    assert "%ynn_fusion" in prog.lower(*args).compile().as_text()
    np.testing.assert_allclose(prog(*args), jax.jit(fn)(*args), rtol=1e-5, atol=1e-6)


YNN = "xla_cpu_experimental_ynn_fusion_type"
EMITTERS = "xla_cpu_use_fusion_emitters"


@pytest.mark.parametrize("setting, expected", [
    (dict(), (YNN, EMITTERS)),
    (dict(env={"JAXSHADE_XLA_DEFAULTS": "0"}), None),
    (dict(env={"JAXSHADE_XLA_DEFAULTS": "0"}, call=True), (YNN, EMITTERS)),  # the function wins over the variable
    (dict(call=False), None),
    (dict(env={"XLA_FLAGS": f"--{YNN}=LIBRARY_FUSION_TYPE_REDUCE"}), (EMITTERS,)),  # the user's flag wins
    (dict(env={"XLA_FLAGS": f"--{YNN}=LIBRARY_FUSION_TYPE_REDUCE --{EMITTERS}=true"}), None),
    (dict(platform="gpu"), None),
    (dict(version=(0, 9)), None),
    (dict(version=(0, 11)), None),
    (dict(version=None), None),
])
def test_options_gate(defaults_restored, monkeypatch, setting, expected):
    """Options on the CPU backend, on a measured jaxlib, unless switched off; an option the user's
    XLA_FLAGS sets is left out."""
    monkeypatch.delenv("JAXSHADE_XLA_DEFAULTS", raising=False)
    monkeypatch.delenv("XLA_FLAGS", raising=False)
    for k, v in setting.get("env", {}).items():
        monkeypatch.setenv(k, v)
    monkeypatch.setattr(_jit, "platform", lambda: setting.get("platform", "cpu"))
    monkeypatch.setattr(_jit, "_jaxlib_version", lambda: setting.get("version", (0, 10)))
    if "call" in setting:
        _jit.set_xla_defaults(setting["call"])
    want = None if expected is None else {k: _jit.CPU_OPTIONS[k] for k in expected}
    assert _jit.compiler_options() == want


def test_program_inside_a_users_jit(defaults_restored):
    """Called inside another jit (traced or only constant arguments), a jaxshade program is part of the
    outer program (XLA rejects options on an inner jit) and gives the same values; called eagerly under
    grad it keeps its options."""
    fn, (x, y) = _reduction_grad()
    prog = program_jit(lambda x, y: fn(x, y) * 2)
    ref = prog(x, y)
    np.testing.assert_allclose(jax.jit(lambda y: prog(x, y))(y), ref, rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(jax.jit(lambda: prog(x, y))(), ref, rtol=1e-5, atol=1e-6)  # constants only
    g = jax.grad(lambda y: jnp.sum(prog(x, y)))(y)
    np.testing.assert_allclose(g, jax.grad(lambda y: jnp.sum(fn(x, y) * 2))(y), rtol=1e-4, atol=1e-5)
    keys = {k[0] for k in prog._jitted}
    assert None in keys and (_jit.compiler_options() is None or len(keys) == 2)


def test_set_xla_defaults_rejects_non_bool():
    with pytest.raises(js.OptionError, match="True, False or None"):
        _jit.set_xla_defaults("no")


def test_platform_follows_the_default_device():
    assert _jit.platform() == jax.default_backend()
    with jax.default_device(jax.devices("cpu")[0]):
        assert _jit.platform() == "cpu"


# ----------------------------------------------------------------------------- fences by backend
def _primitive_names(fn, *args):
    jaxpr = jax.make_jaxpr(fn)(*args)
    names = set()

    def walk(j):
        for e in j.eqns:
            names.add(e.primitive.name)
            for sub in jax.extend.core.jaxprs_in_params(e.params):
                walk(sub)

    walk(jaxpr.jaxpr)
    return names


def _fenced_cases():
    """(function, argument, the plain function's value) for a fence and a fenced derivative."""
    x = jnp.arange(6.0).reshape(2, 3)
    return [(lambda x: fenced(jnp.sin)(x) * 2, x, jnp.sin(x) * 2),
            (lambda x: jax.grad(lambda x: jnp.sum(fenced_derivatives(jnp.sin)(x) ** 2))(x), x,
             2 * jnp.sin(x) * jnp.cos(x))]


@pytest.mark.parametrize("case", range(2))
@pytest.mark.parametrize("where, mode, fences", [("cpu", None, True), ("gpu", None, False), ("tpu", None, False),
                                                 ("gpu", "on", True), ("cpu", "off", False)])
def test_fences_only_on_cpu(defaults_restored, monkeypatch, case, where, mode, fences):
    """On a non-CPU backend a fenced function traces to the function itself (no conditional, no RNG);
    set_fences forces them either way. Values are the plain function's."""
    monkeypatch.setattr(_jit, "platform", lambda: where)
    _fence.set_fences(mode)
    fn, x, ref = _fenced_cases()[case]
    names = _primitive_names(fn, x)
    assert "cond" in names if fences else not names & {"cond", "rng_uniform", "custom_jvp_call"}
    assert ("rng_uniform" in names) is fences
    np.testing.assert_allclose(jax.jit(fn)(x), ref, rtol=1e-6, atol=1e-6)


def test_fence_mode_validated(defaults_restored, monkeypatch):
    with pytest.raises(js.OptionError, match="fences mode"):
        _fence.set_fences("sometimes")
    monkeypatch.setenv("JAXSHADE_FENCES", "maybe")
    with pytest.raises(js.OptionError, match="JAXSHADE_FENCES"):
        _fence.fences_on()


def test_render_program_per_backend_same_image(monkeypatch):
    """The renderer's program traced for another backend has no fence, and (run here on the CPU) gives the
    same image; each setting is its own compiled program."""
    sc = js.cat_scene((24, 24))
    plan = js.plan_raster(sc.mesh, sc.camera)
    args = (sc, "flat", ("ambient",), plan, False)
    assert {"cond", "rng_uniform"} <= _primitive_names(lambda s: render_module._render_hard(s, *args[1:]), sc)
    cpu = render_module._render_hard_jit(*args)[0]
    monkeypatch.setattr(_jit, "platform", lambda: "gpu")
    assert not {"cond", "rng_uniform"} & _primitive_names(lambda s: render_module._render_hard(s, *args[1:]), sc)
    gpu = render_module._render_hard_jit(*args)[0]
    np.testing.assert_allclose(gpu, cpu, atol=1e-6)
    # (options, platform, trace-time settings: fences)
    assert (None, "gpu", (False,)) in render_module._render_hard_jit._jitted


# ----------------------------------------------------------------------------- no host reads per eager render
@pytest.fixture
def host_reads(monkeypatch):
    """Counts reads of device arrays' values on the host (np.asarray, float, int, bool all go through _value)."""
    from jax._src import array

    counter = {"n": 0}
    prop = array.ArrayImpl._value

    def counted(self):
        counter["n"] += 1
        return prop.fget(self)

    monkeypatch.setattr(array.ArrayImpl, "_value", property(counted))
    return counter


@pytest.mark.parametrize("coverage", ["hard", "soft"])
def test_eager_render_reads_nothing_back_on_accelerators(monkeypatch, host_reads, coverage):
    """A repeated eager render (validated and planned on the first call) reads no array back to the host
    when the backend is not the CPU; on the CPU the overflow count of the automatic plan is still checked."""
    sc = js.cat_scene((24, 24))
    first = js.render(sc, coverage=coverage)  # validates and plans (reads values: a cache miss)
    monkeypatch.setattr(_jit, "platform", lambda: "gpu")
    _fence.set_fences("on")  # as on the CPU (only the read-back differs)
    try:
        host_reads["n"] = 0
        again = jax.block_until_ready(js.render(sc, coverage=coverage))
        assert host_reads["n"] == 0
        monkeypatch.setattr(_jit, "platform", lambda: "cpu")
        js.render(sc, coverage=coverage)
        assert host_reads["n"] >= 1  # the CPU's check of the plan's count: the counter sees reads
    finally:
        _fence.set_fences(None)
    np.testing.assert_allclose(again, first, atol=1e-5)  # compiled without the CPU options: rounding differs


# ----------------------------------------------------------------------------- persistent compilation cache
def test_enable_compilation_cache_stores_programs(tmp_path, monkeypatch):
    """After the call, a newly compiled program is written to the directory (created if missing)."""
    monkeypatch.delenv("JAXSHADE_CACHE_DIR", raising=False)
    path = str(tmp_path / "new" / "cache")
    assert js.enable_compilation_cache(path) == path
    assert jax.config.jax_compilation_cache_dir == path
    jax.block_until_ready(jax.jit(lambda x: jnp.sin(x) * 3.25 + 0.125)(jnp.arange(7.0)))
    assert os.listdir(path), "nothing was written to the cache"


def test_cache_directory_choice(monkeypatch, tmp_path):
    """path argument > $JAXSHADE_CACHE_DIR > JAX's configured directory > the user cache directory."""
    monkeypatch.setenv("JAXSHADE_CACHE_DIR", str(tmp_path / "env"))
    assert js.enable_compilation_cache(str(tmp_path / "arg")) == str(tmp_path / "arg")
    assert js.enable_compilation_cache() == str(tmp_path / "env")
    monkeypatch.delenv("JAXSHADE_CACHE_DIR")
    assert js.enable_compilation_cache() == str(tmp_path / "env")  # what JAX is configured with now
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "xdg"))
    assert _jit.default_cache_dir() == os.path.join(str(tmp_path / "xdg"), "jaxshade", "xla")


def _cli_render(cache_dir, *extra):
    import subprocess

    env = U.env(JAXSHADE_CACHE_DIR=cache_dir, JAX_LOG_COMPILES="1")
    for name in ("JAX_COMPILATION_CACHE_DIR", "JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS"):
        env.pop(name)  # the test session's own cache: only the command line's choice counts here
    proc = subprocess.run(U.cli("render", "--resolution", "48x48", "--out", os.path.join(cache_dir, "..", "r.png"),
                                *extra), env=env, capture_output=True, text=True, timeout=600, cwd=U.REPO)
    assert proc.returncode == 0, proc.stderr[-3000:]
    seconds = float(proc.stdout.split("render time ", 1)[1].split(" s", 1)[0])
    return proc.stderr, seconds


@pytest.mark.parametrize("cmd", [["render"], ["demo", "--out", "d"], ["fit", "scene.npy", "target.png"]])
def test_cli_commands_use_the_cache_unless_opted_out(cmd):
    from jaxshade.cli import build_parser

    parser = build_parser()
    assert parser.parse_args(cmd).compile_cache is True
    assert parser.parse_args(cmd + ["--no-compile-cache"]).compile_cache is False


@pytest.mark.slow
def test_cli_second_render_hits_the_compilation_cache(tmp_path):
    """`jaxshade render` turns the persistent cache on: a second run in a fresh process loads the render
    program from it (and --no-compile-cache does not); the plan is counted on the host, compiling nothing."""
    cache = str(tmp_path / "cache")
    log1, first = _cli_render(cache)
    assert "Persistent compilation cache hit for 'jit__render_hard'" not in log1
    log2, second = _cli_render(cache)
    assert "Persistent compilation cache hit for 'jit__render_hard'" in log2
    assert "jit__count" not in log1 + log2
    log3, _ = _cli_render(cache, "--no-compile-cache")
    assert "Persistent compilation cache hit" not in log3
    print(f"first run {first:.2f} s, second {second:.2f} s")  # reported, not asserted: wall time is noise here


# ----------------------------------------------------------------------------- benchmarks/gpu.py
def _gpu_benchmark():
    import importlib.util

    spec = importlib.util.spec_from_file_location("bench_gpu", os.path.join(U.REPO, "benchmarks", "gpu.py"))
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def test_gpu_benchmark_skips_without_a_gpu(monkeypatch, capsys, tmp_path):
    bench = _gpu_benchmark()
    monkeypatch.setattr(bench, "gpu_device", lambda: None)
    out = tmp_path / "gpu.md"
    assert bench.main(["--out", str(out)]) == 0
    assert "skipped: no GPU" in capsys.readouterr().out
    assert not out.exists()


@pytest.mark.slow
def test_gpu_benchmark_smoke_on_the_cpu(tmp_path):
    """--force-cpu --quick runs every section (hard, soft, fitting, fences) and writes the report."""
    out = tmp_path / "gpu.md"
    assert _gpu_benchmark().main(["--force-cpu", "--quick", "--out", str(out)]) == 0
    text = out.read_text()
    for section in ("Hard path", "Soft path", "Fitting", "Fences forced on"):
        assert section in text
    assert text.count("| cat (3954 tris) |") == 2  # hard and soft rows
    assert "| hard render, phong |" in text and "| soft forward+backward |" in text
