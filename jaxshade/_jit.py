"""jaxshade's compiled programs: ``jax.jit`` with per-program XLA:CPU options, and the backend they target.

Nothing here changes the process: no environment variable is written and no
JAX setting is changed. Instead each of jaxshade's top-level programs is
compiled with options of its own (``jax.jit(..., compiler_options=...)``),
chosen when it is called:

* on the CPU backend, with a jaxlib it was measured on (0.10.x; XLA rejects
  options it does not know), :data:`CPU_OPTIONS` switches off jaxlib's YNN
  reduction fusions. A renderer's backward pass is full of small reductions
  (every ``[L, Q]`` per-light quantity reduced back over the L lights), which
  those fusions turn into loops that recompute the fused expression: measured
  in one process, interleaved, the backward of normalized light directions for
  131k fragments and 3 lights took 150 ms with them and 8 ms without;
* on any other backend, or when switched off, no option at all.

Switch: the environment variable ``JAXSHADE_XLA_DEFAULTS=0`` (read, never
written) or :func:`set_xla_defaults` (``False`` off, ``True`` on, ``None``
back to the variable). A user's own ``XLA_FLAGS`` that mentions the option
wins (jaxshade then adds nothing). The options apply to the programs jaxshade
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

import jax

__all__ = ["program_jit", "platform", "compiler_options", "set_xla_defaults", "CPU_OPTIONS",
           "enable_compilation_cache", "default_cache_dir"]

#: the XLA:CPU options (empty value: no YNN fusions at all)
CPU_OPTIONS = {"xla_cpu_experimental_ynn_fusion_type": ""}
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


def _user_sets_it() -> bool:
    return any(name in os.environ.get("XLA_FLAGS", "") for name in CPU_OPTIONS)


def compiler_options(target: str | None = None) -> dict | None:
    """The options a jaxshade program gets on ``target`` (default: :func:`platform`), or None."""
    if (target or platform()) != "cpu" or not _enabled() or _user_sets_it():
        return None
    v = _jaxlib_version()
    if v is None or not TESTED_JAXLIB[0] <= v < TESTED_JAXLIB[1]:
        return None
    return dict(CPU_OPTIONS)


class _Program:
    """A jitted function compiled per setting: (compiler options, fences), both chosen at call time.

    Calls, ``lower``, ``trace``, ``eval_shape`` and any other attribute go to the
    ``jax.jit`` object of the current setting.
    """

    def __init__(self, fn, jit_kwargs):
        self._fn, self._kw, self._jitted = fn, jit_kwargs, {}
        functools.update_wrapper(self, fn)

    def _current(self, nested: bool = False):
        from ._fence import fences_on  # the fences are traced in: one program per setting

        opts = None if nested else compiler_options()
        key = (None if opts is None else tuple(sorted(opts.items())), fences_on())
        jitted = self._jitted.get(key)
        if jitted is None:
            jitted = self._jitted[key] = jax.jit(self._fn, compiler_options=opts, **self._kw)
        return jitted

    def __call__(self, *args, **kwargs):
        jitted = self._current()
        try:
            return jitted(*args, **kwargs)
        except ValueError as e:  # inside another jit's trace: compiler options belong to the outer program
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
