"""JAX's persistent compilation cache, on by default for every process that imports cflow_jax.

A fit compiles its EM program once per model shape; with the cache a second process loads
the compiled programs from disk instead of compiling them again. The directory is

    $CFLOW_JAX_CACHE_DIR                  if set ("off" disables the cache),
    else $XDG_CACHE_HOME/cflow_jax/xla    if XDG_CACHE_HOME is set,
    else ~/.cache/cflow_jax/xla.

A cache directory configured in jax itself (``jax.config.update("jax_compilation_cache_dir",
...)`` or ``JAX_COMPILATION_CACHE_DIR``) is left alone. A directory that cannot be written
gives one warning and the process runs uncached. Entries are written whatever their compile
time (``jax_persistent_cache_min_compile_time_secs = 0``).

This module does not import jax: when jax is not imported yet, the settings go through the
environment variables jax reads at import (so ``import cflow_jax`` stays light, and child
processes inherit the same cache); a variable set that way is marked, so that a child
process with its own CFLOW_JAX_CACHE_DIR (e.g. "off") does not take it for the user's choice.
"""

from __future__ import annotations

import os
import sys
import tempfile
import warnings

ENV = "CFLOW_JAX_CACHE_DIR"
OFF = "off"
_JAX_DIR = "JAX_COMPILATION_CACHE_DIR"
_JAX_MIN_TIME = "JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS"
_MARK = "_CFLOW_JAX_SET_XLA_CACHE"


def default_cache_dir() -> str | None:
    """The cache directory the environment asks for, or None when CFLOW_JAX_CACHE_DIR=off."""
    value = os.environ.get(ENV, "").strip()
    if value.lower() == OFF:
        return None
    if value:
        return os.path.abspath(os.path.expanduser(value))
    base = os.environ.get("XDG_CACHE_HOME", "").strip() or os.path.join(os.path.expanduser("~"), ".cache")
    return os.path.join(os.path.abspath(base), "cflow_jax", "xla")


def _unwritable(path: str) -> str | None:
    """None if files can be created in path (made if missing), else the reason."""
    try:
        os.makedirs(path, exist_ok=True)
        with tempfile.TemporaryFile(dir=path):
            pass
    except OSError as e:
        return f"{type(e).__name__}: {e}"
    return None


def _forget_inherited() -> None:
    """Drops JAX_* cache variables that a parent process's cflow_jax set (not the user's)."""
    mark = os.environ.get(_MARK)
    if mark is not None and os.environ.get(_JAX_DIR) == mark:
        os.environ.pop(_JAX_DIR, None)
        if os.environ.get(_JAX_MIN_TIME) == "0":
            os.environ.pop(_JAX_MIN_TIME, None)
    os.environ.pop(_MARK, None)


def enable() -> str | None:
    """Turns the persistent compilation cache on (see the module docstring).

    Returns the directory cflow_jax set, or None (off, configured by the user, or unwritable).
    """
    inherited = os.environ.get(_MARK)
    jax = sys.modules.get("jax")
    if jax is None:
        _forget_inherited()
        if os.environ.get(_JAX_DIR):
            return None  # the user's own setting
    else:
        current = jax.config.jax_compilation_cache_dir
        if current and current != inherited:
            return None
    path = default_cache_dir()
    if path is not None:
        reason = _unwritable(path)
        if reason is not None:
            warnings.warn(
                f"cflow_jax: the compilation cache directory {path} is not writable ({reason}); running without "
                f"the persistent cache. Set {ENV} to a writable directory, or {ENV}=off to silence this.",
                RuntimeWarning,
                stacklevel=3,
            )
            path = None
    if jax is None:
        if path is not None:
            os.environ[_JAX_DIR] = path
            os.environ.setdefault(_JAX_MIN_TIME, "0")
            os.environ[_MARK] = path
        return path
    jax.config.update("jax_compilation_cache_dir", path)
    if path is not None and jax.config.jax_persistent_cache_min_compile_time_secs == 1.0:  # jax's default
        jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.0)
    return path
