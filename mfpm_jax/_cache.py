"""JAX's persistent compilation cache in a user cache directory, for the CLI and notebooks.

The library never turns this on by itself (importing it changes no JAX configuration); the
``mfpm-jax`` command and the notebooks call :func:`enable_compilation_cache`, so that a second
run loads the compiled kernels from disk instead of compiling them again.
"""

from __future__ import annotations

import os

__all__ = ["enable_compilation_cache", "cache_dir"]

ENV_OFF = "MFPM_JAX_NO_CACHE"
ENV_DIR = "MFPM_JAX_CACHE_DIR"


def cache_dir() -> str:
    """``$MFPM_JAX_CACHE_DIR``, else ``$XDG_CACHE_HOME/mfpm_jax/jax``, else ``~/.cache/...``."""
    if os.environ.get(ENV_DIR):
        return os.environ[ENV_DIR]
    base = os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
    return os.path.join(base, "mfpm_jax", "jax")


def enable_compilation_cache(path: str | None = None) -> str | None:
    """Point JAX's persistent compilation cache at a user cache directory.

    Every compiled kernel is stored, whatever its compile time: a scene's run compiles many
    small kernels, and together they are most of a short run's time.

    Args:
        path: the directory; None takes :func:`cache_dir`.

    Returns:
        The directory in use, or None when ``MFPM_JAX_NO_CACHE`` is set to anything but
        ``""``/``"0"`` or the directory cannot be created (the run then compiles as usual).
    """
    if os.environ.get(ENV_OFF, "") not in ("", "0"):
        return None
    path = path or cache_dir()
    try:
        os.makedirs(path, exist_ok=True)
    except OSError:
        return None
    if not os.access(path, os.W_OK):
        return None
    import jax

    jax.config.update("jax_compilation_cache_dir", path)
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.0)
    jax.config.update("jax_persistent_cache_min_entry_size_bytes", 0)
    return path
