"""JAX's persistent compilation cache, on by default: compile once per machine, not once per run.

The directory is `$SKELJAX_CACHE_DIR`, else `$XDG_CACHE_HOME/skeljax/jax`, else
`~/.cache/skeljax/jax`. `SKELJAX_CACHE_DIR=off` (or `0`, `none`, empty) switches it off; so does
`skeljax --no-cache`. A cache directory the user already gave JAX (`JAX_COMPILATION_CACHE_DIR`
or `jax.config`) is left alone. JAX writes each entry under a new name and renames it into
place, so concurrent processes sharing the directory are safe.
"""

from __future__ import annotations

import os
import threading
from pathlib import Path

_OFF = {"", "0", "off", "none", "false", "no"}
_lock = threading.Lock()
_done = False
_disabled = False


def cache_dir() -> Path | None:
    """Where skeljax keeps compiled programs, or None when switched off."""
    env = os.environ.get("SKELJAX_CACHE_DIR")
    if env is not None:
        return None if env.strip().lower() in _OFF else Path(env).expanduser()
    base = os.environ.get("XDG_CACHE_HOME") or str(Path.home() / ".cache")
    return Path(base) / "skeljax" / "jax"


def enable_compilation_cache() -> Path | None:
    """Point JAX's persistent compilation cache at `cache_dir()` (once per process; idempotent).
    Returns the directory in use, or None (off, or not writable: then JAX compiles as usual)."""
    global _done
    import jax

    with _lock:
        current = jax.config.jax_compilation_cache_dir
        if _done or current:
            _done = True
            return Path(current) if current else None
        _done = True
        path = cache_dir()
        if path is None:
            return None
        try:
            path.mkdir(parents=True, exist_ok=True)
        except OSError:
            return None
        jax.config.update("jax_compilation_cache_dir", str(path))
        # Every program of skeljax is worth keeping: small ones compile in ~1 s each too.
        jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.0)
        jax.config.update("jax_persistent_cache_min_entry_size_bytes", 0)
        return path


def disable_compilation_cache() -> None:
    """Keep this process from switching the cache on (the CLI's `--no-cache`); the program store
    (`_programs`) stays off too."""
    global _done, _disabled
    with _lock:
        _done = _disabled = True


def cache_disabled() -> bool:
    """Whether `disable_compilation_cache` was called in this process."""
    return _disabled
