"""JAX's persistent compilation cache for the CLI (`cache=true`, the default): a second
run of the same program loads the compiled executables from disk instead of compiling
them (jax.readthedocs.io, "Persistent compilation cache").

A cached executable is the program that would have been compiled: the same numbers. JAX
counts the cache as trusted (an executable in it runs as code), so the default folder is
the user's own cache folder. Programs with host callbacks (the gymnasium bridge's envs)
are compiled each time: JAX does not cache them.
"""

from __future__ import annotations

import os
from pathlib import Path

# JAX's monitoring events for a program found in, or missing from, the cache.
HIT, MISS = "/jax/compilation_cache/cache_hits", "/jax/compilation_cache/cache_misses"


def default_dir() -> Path:
    """`$XDG_CACHE_HOME/ceril_jax/jax`, else `~/.cache/ceril_jax/jax`."""
    base = os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache"
    return Path(base) / "ceril_jax" / "jax"


class _Counts:
    """The cache's hits and misses in this process (a JAX event listener)."""

    def __init__(self):
        self.hits = self.misses = 0

    def __call__(self, event: str, **kwargs) -> None:
        if event == HIT:
            self.hits += 1
        elif event == MISS:
            self.misses += 1


COUNTS = _Counts()
_listening = []


def enable(directory: str | Path = "") -> Path:
    """Compiled programs kept in `directory` (empty: JAX's own `JAX_COMPILATION_CACHE_DIR`
    where it is set, else `default_dir()`), every one of them unless JAX's
    `JAX_PERSISTENT_CACHE_MIN_*` variables say otherwise (by default JAX keeps only those
    that compile for over a second); its folder. Call before the first compilation of the
    process: JAX reads the setting once."""
    import jax

    folder = Path(directory or os.environ.get("JAX_COMPILATION_CACHE_DIR") or default_dir()).expanduser()
    folder.mkdir(parents=True, exist_ok=True)
    jax.config.update("jax_compilation_cache_dir", str(folder))
    if "JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS" not in os.environ:
        jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.0)
    if "JAX_PERSISTENT_CACHE_MIN_ENTRY_SIZE_BYTES" not in os.environ:
        jax.config.update("jax_persistent_cache_min_entry_size_bytes", -1)
    if not _listening:
        jax.monitoring.register_event_listener(COUNTS)
        _listening.append(COUNTS)
    return folder
