"""JAX's persistent compilation cache for jaxvpt's programs, on by default.

A fit or render compiles a few large XLA programs; with the cache, a later
process loads them instead of compiling again (it still traces them).  The
directory is ``$JAXVPT_CACHE_DIR``, else ``$XDG_CACHE_HOME/jaxvpt``, else
``~/.cache/jaxvpt``; ``JAXVPT_CACHE_DIR=off`` turns the cache off, and a cache
directory already configured for JAX (``JAX_COMPILATION_CACHE_DIR`` or
``jax.config``) is used as it is.

A compilation cache holds executable code that JAX runs without checking:
the directory is created for the user alone (mode 0700), and one owned by
another user or writable by others is not used (with a warning).  Never share
a cache directory between users.
"""

from __future__ import annotations

import functools
import os
import stat
import warnings
from pathlib import Path
from typing import Optional

ENV = "JAXVPT_CACHE_DIR"
OFF = ("off", "none", "0", "false", "")
_enabled: Optional[Path] = None


def default_dir() -> Optional[Path]:
    """The cache directory jaxvpt would use (None: switched off)."""
    v = os.environ.get(ENV)
    if v is not None:
        return None if v.strip().lower() in OFF else Path(v).expanduser()
    base = os.environ.get("XDG_CACHE_HOME") or str(Path.home() / ".cache")
    return Path(base) / "jaxvpt"


def private_dir(path: Path) -> Optional[str]:
    """Create ``path`` (mode 0700) if needed; ``None`` if it is safe to use, else why not."""
    try:
        path.mkdir(mode=0o700, parents=True, exist_ok=True)
        st = path.stat()
    except OSError as e:
        return f"it cannot be created or read ({e.strerror})"
    if not stat.S_ISDIR(st.st_mode):
        return "it is not a directory"
    if hasattr(os, "getuid") and st.st_uid != os.getuid():
        return "it belongs to another user"
    if st.st_mode & (stat.S_IWGRP | stat.S_IWOTH):
        return f"other users can write to it (mode {stat.S_IMODE(st.st_mode):04o}); run chmod 700 {path}"
    return None


def enable() -> Optional[Path]:
    """Point JAX's persistent compilation cache at jaxvpt's directory (idempotent).

    Returns the directory in use, or None when the cache is off.  Thresholds
    are 0, so every program jaxvpt compiles is cached.  Call before the first
    compilation of the process (importing jaxvpt does).
    """
    global _enabled
    import jax

    configured = jax.config.jax_compilation_cache_dir
    if configured:
        _enabled = Path(configured)
        return _enabled
    d = default_dir()
    if d is None:
        return None
    problem = private_dir(d)
    if problem is not None:
        warnings.warn(f"jaxvpt: not using the compilation cache at {d}: {problem}. A compilation cache holds "
                      f"executable code; use a directory only you can write to ({ENV}=DIR), or {ENV}=off.",
                      stacklevel=2)
        return None
    jax.config.update("jax_compilation_cache_dir", str(d))
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.0)
    jax.config.update("jax_persistent_cache_min_entry_size_bytes", 0)
    _enabled = d
    return d


def current() -> Optional[Path]:
    """The cache directory in use (None: off)."""
    return _enabled


@functools.cache
def lapack_ready() -> None:
    """JAX sets up its CPU LAPACK kernels when it first lowers an op that calls one (the
    solver's small eigen and inverse solves, p >= 3); a process that only loads a stored
    executable never lowers one, and running it then crashes.  Lowering a tiny eigh once
    sets them up."""
    import jax
    import jax.numpy as jnp

    if jax.default_backend() == "cpu":
        jax.jit(jnp.linalg.eigh).lower(jnp.eye(2, dtype=jnp.float32))
