"""JAX's persistent compilation cache for the CLI (`cache=true`, the default): a second
run of the same program loads the compiled executables from disk instead of compiling
them (jax.readthedocs.io, "Persistent compilation cache").

JAX's cache is keyed by the traced program, so a second run still traces the trainer in
Python and lowers it (seconds). `compile_program` keeps that traced program in the same
folder too (`traced/`, each a serialized `jax.export.Exported`), under a key of
everything it depends on: a later process with the same key reads it back and compiles
it, or loads its executable from JAX's cache.

A cached executable is the program that would have been compiled: the same numbers. JAX
counts the cache as trusted (an executable in it runs as code; a traced program is read
with pickle), so the default folder is the user's own cache folder. Programs with host
callbacks (the gymnasium bridge's envs) are traced and compiled each time: JAX does not
cache or serialize them.
"""

from __future__ import annotations

import hashlib
import os
import pickle
from importlib import metadata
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
_folder: list[Path] = []  # the folder `enable` set, for the traced programs
# The JAX settings a trace reads (dtypes, promotion, random bits, matmul precision).
_TRACE_FLAGS = (
    "jax_enable_x64",
    "jax_default_matmul_precision",
    "jax_default_prng_impl",
    "jax_numpy_rank_promotion",
    "jax_numpy_dtype_promotion",
    "jax_threefry_partitionable",
)


def enable(directory: str | Path = "") -> Path:
    """Compiled programs kept in `directory` (empty: JAX's own `JAX_COMPILATION_CACHE_DIR`
    where it is set, else `default_dir()`), every one of them unless JAX's
    `JAX_PERSISTENT_CACHE_MIN_*` variables say otherwise (by default JAX keeps only those
    that compile for over a second); its folder. Call before the first compilation of the
    process: JAX reads the setting once."""
    import jax

    folder = Path(directory or os.environ.get("JAX_COMPILATION_CACHE_DIR") or default_dir()).expanduser()
    folder.mkdir(parents=True, exist_ok=True)
    _folder[:] = [folder]
    jax.config.update("jax_compilation_cache_dir", str(folder))
    if "JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS" not in os.environ:
        jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.0)
    if "JAX_PERSISTENT_CACHE_MIN_ENTRY_SIZE_BYTES" not in os.environ:
        jax.config.update("jax_persistent_cache_min_entry_size_bytes", -1)
    if not _listening:
        jax.monitoring.register_event_listener(COUNTS)
        _listening.append(COUNTS)
    return folder


def compile_program(fn, args: tuple, key: str | None):
    """The jitted `fn` compiled for `args`, and whether its traced program was read from
    disk: `fn.lower(*args).compile()`, or, once `enable` has set a folder and `key` names
    everything the trace reads besides the arguments (a config, say), through the folder's
    `traced/` copy of the program (written on the first call). The compiled program takes
    and returns the same trees as `fn`."""
    import jax

    leaves, in_tree = jax.tree.flatten(args)
    if key is not None and _folder:
        path = _traced_path(key, leaves, in_tree)
        read = _read(path)
        if read is not None:
            try:
                return _compiled(*read, leaves, in_tree), True
            except Exception:  # a program this JAX cannot compile after all: traced again
                pass
        try:
            return _compiled(*_export(fn, leaves, in_tree, path), leaves, in_tree), False
        except Exception:  # what jax.export cannot serialize: traced as without a folder
            pass
    return fn.lower(*args).compile(), False


def _compiled(exported, out_tree, leaves, in_tree):
    """The Exported compiled for `leaves`, called with and returning trees."""
    import jax

    compiled = jax.jit(exported.call).lower(*leaves).compile()

    def call(*args):
        leaves, tree = jax.tree.flatten(args)
        if tree != in_tree:
            raise TypeError(f"the program was compiled for arguments {in_tree}, called with {tree}")
        return jax.tree.unflatten(out_tree, compiled(*leaves))

    return call


def _traced_path(key: str, leaves, in_tree) -> Path:
    """The file of the traced program of `key` at these arguments, on this code and JAX."""
    import jax

    from ceril_jax import provenance

    versions = [metadata.version(p) for p in ("jax", "jaxlib", "flax", "optax", "numpy")]
    parts = [
        key,
        provenance.training_code_digest(),
        *versions,
        jax.default_backend(),
        *[f"{name}={getattr(jax.config, name)}" for name in _TRACE_FLAGS],
        str(in_tree),
        *[str(jax.typeof(x)) for x in leaves],
    ]
    digest = hashlib.sha256("\n".join(map(str, parts)).encode()).hexdigest()[:32]
    return _folder[0] / "traced" / f"{digest}.pkl"


def _read(path: Path):
    """(the Exported, its output tree) kept at `path`; None where there is none or it is
    unreadable (a write cut short, another version's file): it is traced again."""
    import jax

    try:
        blob = pickle.loads(path.read_bytes())
        return jax.export.deserialize(bytearray(blob["exported"])), blob["out_tree"]
    except Exception:  # any damage reads as a missing program
        return None


def _export(fn, leaves, in_tree, path: Path):
    """`fn` traced over flat arguments, serialized to `path` (atomically); (the Exported,
    its output tree)."""
    import jax

    out_tree = []

    def flat(*leaves):
        out, tree = jax.tree.flatten(fn(*jax.tree.unflatten(in_tree, leaves)))
        out_tree.append(tree)
        return out

    exported = jax.export.export(jax.jit(flat))(*leaves)
    blob = pickle.dumps({"exported": bytes(exported.serialize()), "out_tree": out_tree[0]})
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(f".tmp{os.getpid()}")
    tmp.write_bytes(blob)
    os.replace(tmp, path)
    return exported, out_tree[0]
