"""jaxshade's compiled programs: ``jax.jit`` with per-program XLA:CPU options, and the backend they target.

Nothing here changes the process: no environment variable is written and no
JAX setting is changed. Instead each of jaxshade's top-level programs is
compiled with options of its own (``jax.jit(..., compiler_options=...)``),
chosen when it is called:

* on the CPU backend, with a jaxlib it was measured on (0.10.x; XLA rejects
  options it does not know), :data:`CPU_OPTIONS`:

  - ``xla_cpu_experimental_ynn_fusion_type=""`` switches off jaxlib's YNN
    reduction fusions. A renderer's backward pass is full of small reductions
    (every ``[L, Q]`` per-light quantity reduced back over the L lights), which
    those fusions turn into loops that recompute the fused expression: measured
    in one process, interleaved, the backward of normalized light directions for
    131k fragments and 3 lights took 150 ms with them and 8 ms without;
  - ``xla_cpu_use_fusion_emitters=False`` emits XLA:CPU's loop fusions with its
    older elemental emitter instead of the MLIR fusion emitters, which spend far
    longer compiling a program of many small fusions (the rasterizer's window
    buckets, the shading's per-light terms). A trade, measured on an idle 2-core
    machine, each program compiled both ways in one process and timed
    interleaved: compile CPU time -30 to -45% (the cat's hard render at 512^2
    5.86 -> 3.46 s, soft forward+backward of an 80k sphere 21.5 -> 15.3 s), warm
    hard renders 6-38% slower (the cat 7.4 -> 7.8 ms, the 80k sphere 16.3 ->
    20.2 ms), soft forward+backward -8% / +11% (see docs/performance.md);
* on any other backend, or when switched off, no option at all.

Switch: the environment variable ``JAXSHADE_XLA_DEFAULTS=0`` (read, never
written) or :func:`set_xla_defaults` (``False`` off, ``True`` on, ``None``
back to the variable). An option that the user's own ``XLA_FLAGS`` mentions
is theirs (jaxshade then leaves that one out). The options apply to the programs jaxshade
compiles itself (its functions called eagerly, also under an eager ``grad`` or
``vmap``). A jaxshade function called inside the user's own ``jax.jit`` is part
of the user's program, compiled with the user's options: pass
``compiler_options=jaxshade.compiler_options()`` to that ``jax.jit`` to get
them there too (XLA accepts options on the outermost ``jit`` only).

The backend is :func:`platform`: the platform of JAX's default device
(``jax.default_device`` when set, e.g. by ``with jax.default_device(...)``,
else ``jax.default_backend()``), read each time a program is called or traced.
:mod:`jaxshade._fence` asks it too. A program is traced and compiled once per
(options, fences) setting, so changing either takes effect at the next call.
"""
from __future__ import annotations

import functools
import os
import weakref

import jax
import numpy as np

__all__ = ["program_jit", "platform", "compiler_options", "set_xla_defaults", "CPU_OPTIONS",
           "enable_compilation_cache", "default_cache_dir", "count_compiles", "CompileStats", "memory_mappings",
           "check_mappings", "FIT_MAPPINGS", "release_programs", "RELEASE_MAPPINGS"]

#: the XLA:CPU options (see the module docstring; an empty YNN type: no YNN fusions at all)
CPU_OPTIONS = {"xla_cpu_experimental_ynn_fusion_type": "", "xla_cpu_use_fusion_emitters": False}
#: [lower, upper) of the jaxlib (major, minor) versions the options were measured on
TESTED_JAXLIB = ((0, 10), (0, 11))

_override: bool | None = None  # set_xla_defaults; None: the environment variable decides


def platform() -> str:
    """The platform ("cpu", "gpu", "tpu", ...) jaxshade builds for: that of JAX's default device."""
    dev = jax.config.jax_default_device
    if dev is None:
        return jax.default_backend()
    return dev if isinstance(dev, str) else dev.platform


def set_xla_defaults(enabled: bool | None) -> None:
    """Switch jaxshade's XLA:CPU options on (True) or off (False) for its next calls; None: the
    environment variable ``JAXSHADE_XLA_DEFAULTS`` decides again (default on; ``0``: off)."""
    global _override
    if enabled is not None and not isinstance(enabled, bool):
        from .errors import OptionError

        raise OptionError(f"set_xla_defaults expects True, False or None, got {enabled!r}")
    _override = enabled


def _enabled() -> bool:
    if _override is not None:
        return _override
    return os.environ.get("JAXSHADE_XLA_DEFAULTS", "1") != "0"


@functools.lru_cache(maxsize=None)
def _jaxlib_version():
    try:
        import jaxlib

        major, minor = jaxlib.__version__.split(".")[:2]
        return int(major), int(minor)
    except Exception:  # noqa: BLE001 - unknown layout: add no options
        return None


def compiler_options(target: str | None = None) -> dict | None:
    """The options a jaxshade program gets on ``target`` (default: :func:`platform`), or None.

    Those of :data:`CPU_OPTIONS` that the user's ``XLA_FLAGS`` does not mention (theirs win)."""
    if (target or platform()) != "cpu" or not _enabled():
        return None
    v = _jaxlib_version()
    if v is None or not TESTED_JAXLIB[0] <= v < TESTED_JAXLIB[1]:
        return None
    flags = os.environ.get("XLA_FLAGS", "")
    return {k: v for k, v in CPU_OPTIONS.items() if k not in flags} or None


def _staged(x) -> bool:
    """Whether ``x`` is being staged into another program (traced by ``jit``), not computed eagerly
    (possibly under an eager ``vmap`` or ``grad``, whose tracers wrap values)."""
    while isinstance(x, jax.core.Tracer):
        if x.to_concrete_value() is not None:
            return False
        inner = getattr(x, "val", getattr(x, "primal", None))  # vmap's and grad's tracers wrap a value
        if not isinstance(inner, (jax.core.Tracer, jax.Array, np.ndarray, np.generic, int, float, complex)):
            return True  # jit's tracers hold a variable of the program being built
        x = inner
    return False


#: every program_jit function (release_programs clears them) and the other holders of jaxshade's jitted functions
#: (callables that clear theirs: jaxshade.replan's Replanner programs)
_PROGRAMS: "weakref.WeakSet" = weakref.WeakSet()
_RELEASE_HOOKS: list = []

#: settings read while tracing (the fences: jaxshade._fence registers ``fences_on``): one program per value
#: (and per :func:`platform`, which the CPU-only code paths read while tracing)
TRACE_SETTINGS: list = []


class _Program:
    """A jitted function compiled per setting: (compiler options, fences), both chosen at call time.

    Calls, ``lower``, ``trace``, ``eval_shape`` and any other attribute go to the
    ``jax.jit`` object of the current setting.
    """

    def __init__(self, fn, jit_kwargs):
        self._fn, self._kw, self._jitted = fn, jit_kwargs, {}
        functools.update_wrapper(self, fn)
        _PROGRAMS.add(self)

    def clear_cache(self) -> None:
        """Drop this function's compiled programs (every setting's)."""
        for jitted in self._jitted.values():
            jitted.clear_cache()

    def _current(self, nested: bool = False):
        opts = None if nested else compiler_options()
        key = (None if opts is None else tuple(sorted(opts.items())), platform(),
               tuple(setting() for setting in TRACE_SETTINGS))
        jitted = self._jitted.get(key)
        if jitted is None:
            jitted = self._jitted[key] = jax.jit(self._fn, compiler_options=opts, **self._kw)
        return jitted

    def __call__(self, *args, **kwargs):
        # inside another jit's trace, compiler options belong to the outer program (XLA takes them there only)
        staged = any(_staged(x) for x in jax.tree_util.tree_leaves((args, kwargs)))
        jitted = self._current(nested=staged)
        try:
            return jitted(*args, **kwargs)
        except ValueError as e:  # staged with constant arguments only (closed over by the outer jit)
            if "compiler_options" not in str(e) or jitted is self._current(nested=True):
                raise
        return self._current(nested=True)(*args, **kwargs)

    def __getattr__(self, name):
        if name.startswith("__") or name in ("_fn", "_kw", "_jitted"):
            raise AttributeError(name)
        return getattr(self._current(), name)


def program_jit(fn=None, *, static_argnames=None, static_argnums=None):
    """``jax.jit(fn, static_argnames=..., static_argnums=...)`` with jaxshade's per-backend settings
    (see the module). Usable as ``program_jit(fn, ...)`` or ``@functools.partial(program_jit, ...)``."""
    kw = {k: v for k, v in (("static_argnames", static_argnames), ("static_argnums", static_argnums))
          if v is not None}
    if fn is None:
        return functools.partial(program_jit, **kw)
    return _Program(fn, kw)


# ----------------------------------------------------------------------------- persistent compilation cache
def default_cache_dir() -> str:
    """``jaxshade/xla`` under the user cache directory (``$XDG_CACHE_HOME``, default ``~/.cache``;
    ``%LOCALAPPDATA%`` on Windows)."""
    base = os.environ.get("XDG_CACHE_HOME") or os.environ.get("LOCALAPPDATA") or os.path.join(
        os.path.expanduser("~"), ".cache")
    return os.path.join(base, "jaxshade", "xla")


def enable_compilation_cache(path: str | None = None, *, min_compile_time_s: float = 0.0) -> str:
    """Turn on JAX's persistent compilation cache, so that a new process reuses compiled programs.

    Args:
      path: cache directory (created if missing). Default: ``$JAXSHADE_CACHE_DIR``, else the directory JAX
        is already configured with (``JAX_COMPILATION_CACHE_DIR``), else :func:`default_cache_dir`.
      min_compile_time_s: programs that compile faster than this are not stored (JAX's default is 1 s;
        0 stores every program, which is what brings a second ``jaxshade render`` under a second).
    Returns:
      the directory used.

    This changes JAX's configuration for the whole process (``jax_compilation_cache_dir`` and
    ``jax_persistent_cache_min_compile_time_secs``): call it from an application, as the ``jaxshade``
    command line does (``--no-compile-cache`` opts out), not from a library. The cache is trusted code:
    do not point it at a directory others can write to.
    """
    from jax.experimental.compilation_cache import compilation_cache as cc

    path = path or os.environ.get("JAXSHADE_CACHE_DIR") or jax.config.jax_compilation_cache_dir or default_cache_dir()
    os.makedirs(path, exist_ok=True)
    jax.config.update("jax_persistent_cache_min_compile_time_secs", float(min_compile_time_s))
    cc.set_cache_dir(path)
    cc.reset_cache()  # JAX decides at its first compilation whether a cache is used: make it look again
    return path


class CompileStats:
    """Programs XLA compiled, and the seconds it spent, while a :func:`count_compiles` block ran.

    Attributes:
      programs: backend compiles (every program, jaxshade's or not, a persistent-cache hit excluded);
      seconds: their backend compile seconds; traces: seconds spent tracing and lowering to MLIR;
      loads: programs loaded from the persistent compilation cache instead.
    """

    def __init__(self):
        self.programs, self.seconds, self.traces, self.loads = 0, 0.0, 0.0, 0

    def __repr__(self) -> str:
        return (f"CompileStats(programs={self.programs}, seconds={self.seconds:.2f}, traces={self.traces:.2f}, "
                f"loads={self.loads})")


_ACTIVE: list = []  # the open count_compiles blocks (nested blocks all count)
_LISTENING = False


def _on_duration(event: str, seconds: float, **_):
    if event == "/jax/core/compile/backend_compile_duration":
        for s in _ACTIVE:
            s.programs += 1
            s.seconds += seconds
    elif event in ("/jax/core/compile/jaxpr_trace_duration", "/jax/core/compile/jaxpr_to_mlir_module_duration"):
        for s in _ACTIVE:
            s.traces += seconds
    elif event == "/jax/compilation_cache/cache_retrieval_time_sec":
        for s in _ACTIVE:
            s.loads += 1


class count_compiles:
    """``with count_compiles() as stats: ...``: count the programs compiled in the block (:class:`CompileStats`).

    Built on ``jax.monitoring``'s compile events (one listener, registered on first use). What a fit or a
    render costs in compilation, as a number a test can hold: ``benchmarks/compile_fits.py`` reports it per fit
    kind, ``tests/test_compile_budget.py`` bounds it, and ``JAXSHADE_TEST_PROFILE`` records it per test.
    """

    def __enter__(self) -> CompileStats:
        global _LISTENING
        if not _LISTENING:
            jax.monitoring.register_event_duration_secs_listener(_on_duration)
            _LISTENING = True
        self.stats = CompileStats()
        _ACTIVE.append(self.stats)
        return self.stats

    def __exit__(self, *exc):
        _ACTIVE.remove(self.stats)
        return False


#: memory mappings a fit may add: a first camera fit of a mesh compiles about 100 programs, which keep 9,000-
#: 11,000 mappings (measured with benchmarks/compile_fits.py, the blob at 64^2: 431 at the process's start,
#: 9,322 after its first camera fit of 98 programs, about 90 a program; issue 23's probe: 11,008 on the cat)
FIT_MAPPINGS = 16384


def memory_mappings() -> tuple[int, int] | None:
    """(this process's memory mappings, the system's limit ``vm.max_map_count``), or None where unknown (not
    Linux). Each compiled XLA:CPU program keeps its mappings for the life of the process."""
    try:
        with open("/proc/self/maps", "rb") as f:
            count = sum(1 for _ in f)
        with open("/proc/sys/vm/max_map_count") as f:
            limit = int(f.read().strip())
    except (OSError, ValueError):
        return None
    return count, limit


#: a fit releases the process's compiled programs (:func:`release_programs`) before it starts when the process
#: holds more memory mappings than this (or than half the system's limit, whichever is lower): a long-lived
#: process that fits one mesh after another keeps at most about this many plus one fit's
RELEASE_MAPPINGS = 24576


def release_programs(*, everything: bool = True) -> tuple[int, int] | None:
    """Drop compiled programs, so that their memory and memory mappings go back to the system.

    Every compiled XLA:CPU program keeps memory mappings while it is cached (about 90 each, measured:
    ``benchmarks/compile_fits.py``), and Linux limits a process to ``vm.max_map_count`` of them (65,530 by
    default): a process that fits mesh after mesh would otherwise crash inside XLA's compiler. Fits call this
    themselves when the process holds more than :data:`RELEASE_MAPPINGS` (see :func:`check_mappings`); the
    next call of a released program compiles it again.

    Args:
      everything: also JAX's own caches (``jax.clear_caches()``: every jitted function's programs, the
        user's too, and those of eager operations, which a new mesh's shapes add); False: jaxshade's and
        fitting's programs only.
    Returns:
      (mappings before, after) where known (Linux), else None.
    """
    import gc

    before = memory_mappings()
    for program in list(_PROGRAMS):
        program.clear_cache()
    for hook in _RELEASE_HOOKS:
        hook()
    if everything:
        jax.clear_caches()
    gc.collect()
    after = memory_mappings()
    return None if before is None or after is None else (before[0], after[0])


def check_mappings(needed: int = FIT_MAPPINGS, what: str = "this fit") -> None:
    """Before a fit compiles: release the process's programs (:func:`release_programs`) when it holds more
    than :data:`RELEASE_MAPPINGS` memory mappings (or half the system's limit), and raise
    :class:`jaxshade.CompileLimitError` when fewer than ``needed`` are left below the limit even then:
    compiling ``what``'s programs would cross it, and XLA would fail inside its compiler and crash the
    process (measured: a process that had fitted two meshes died on the third, before programs were
    released)."""
    from .errors import CompileLimitError

    m = memory_mappings()
    if m is None:
        return
    count, limit = m
    if count > min(RELEASE_MAPPINGS, limit // 2) or count + needed > limit:
        release_programs()
        m = memory_mappings()
        count, limit = m if m is not None else (0, limit)
    if count + needed > limit:
        raise CompileLimitError(
            f"this process holds {count} memory mappings of the {limit} Linux allows (vm.max_map_count), and "
            f"{what} may compile programs needing about {needed} more: XLA would fail inside its compiler "
            "(\"LLVM compilation error: Cannot allocate memory\") and the process would crash. Every compiled "
            "program keeps its mappings while it is cached, and releasing jaxshade's and JAX's programs "
            "(jaxshade.release_programs) did not free enough: fit each mesh in a fresh process (a subprocess "
            "per mesh), release the programs your own code holds, or raise the limit (as root: sysctl -w "
            "vm.max_map_count=262144)")
