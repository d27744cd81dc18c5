"""A run folder's files: atomic writes, orbax checkpoints, and the rules that keep a run whole.

- A fresh run never starts in a folder that already holds one (`check_fresh`); without
  an `out=` the trainer numbers a new folder (`runs/<env>_<model>_<n>`, as
  rl-baselines3-zoo does).
- Files are written to `<name>.tmp` and renamed over `<name>`; a `.tmp` left by an
  interrupted write is removed when a run opens the folder again.
- A checkpoint that cannot be restored (a truncated or missing file) is skipped with a
  warning naming it, and moved to `damaged/`; the previous one is used. orbax writes each
  checkpoint to a temporary folder and renames it when complete, and removes temporary
  folders it finds.
- A write that fails for lack of disk space raises `DiskFullError`, naming the file.
- A run killed between any two of its writes resumes: a checkpoint of a step that is
  already on disk (written by the killed process) is replaced, not refused. The fault
  injection `CERIL_EXIT_AFTER=<write>[:<n>]` ends the process (`os._exit`) right after
  the n-th write of that name (`WRITES`; tests/test_train.py kills a run at each).
- Host state is data: JSON with arrays and bytes as base64 (`encode_host_state`); a run
  folder never holds a pickle, so resuming someone else's folder runs none of its code.
"""

from __future__ import annotations

import base64
import errno
import json
import os
import re
import shutil
import sys
from pathlib import Path

import jax
import numpy as np

# Files whose presence means a folder holds a run.
RUN_FILES = ("config.yaml", "metrics.csv", "evals.json", "eval.json", "checkpoints", "best")


# The writes of a run, in the order a chunk makes them (`CERIL_EXIT_AFTER` names one).
WRITES = ("metrics.csv", "host_state", "checkpoint", "best", "evals.json", "curve.png", "eval.json")
EXIT_AFTER = "CERIL_EXIT_AFTER"
EXIT_CODE = 86  # what an injected fault exits with
_written: dict[str, int] = {}


def written(name: str) -> None:
    """Mark one write of `name` (one of `WRITES`) as done; the fault injection's hook."""
    assert name in WRITES, name
    _written[name] = _written.get(name, 0) + 1
    point = os.environ.get(EXIT_AFTER)
    if point:
        target, _, count = point.partition(":")
        if target == name and _written[name] == int(count or 1):
            sys.stderr.flush()
            os._exit(EXIT_CODE)


class RunFolderError(ValueError):
    """A run folder cannot be used as asked (the message says why and what to do)."""


class DiskFullError(OSError):
    """No space left on the device while writing `filename`."""


def atomic_write(path: Path, data: str | bytes) -> None:
    """Write to a temporary file and rename it over `path`: readers never see half a file."""
    tmp = path.with_name(path.name + ".tmp")
    try:
        _write_file(tmp, data.encode() if isinstance(data, str) else data)
        os.replace(tmp, path)
    except OSError as e:
        tmp.unlink(missing_ok=True)
        if e.errno == errno.ENOSPC:
            raise DiskFullError(errno.ENOSPC, "no space left on device", str(path)) from e
        raise


def _write_file(path: Path, data: bytes) -> None:
    with open(path, "wb") as f:
        f.write(data)
        f.flush()
        os.fsync(f.fileno())


def holds_run(out: Path) -> list[str]:
    """The run files present in `out` (empty: no run there)."""
    return [name for name in RUN_FILES if (out / name).exists()]


def check_fresh(out: Path) -> None:
    """Refuse to start a new run where one already is: nothing of it may be touched."""
    found = holds_run(out)
    if found:
        raise RunFolderError(
            f"out={out} already holds a run ({', '.join(found)}): continue it with resume={out}, or give a new out="
        )


def numbered_folder(root: Path, stem: str) -> Path:
    """The first `root/<stem>_<n>` (n = 1, 2, ...) that does not exist yet."""
    stem = re.sub(r"[^A-Za-z0-9_.-]+", "_", stem)
    taken = [
        int(m.group(1)) for p in root.glob(f"{stem}_*") if (m := re.fullmatch(re.escape(stem) + r"_(\d+)", p.name))
    ]
    return root / f"{stem}_{max(taken, default=0) + 1}"


def remove_temporaries(out: Path) -> list[Path]:
    """Delete the `.tmp` files an interrupted `atomic_write` (or video) left in `out`."""
    patterns = ("*.tmp", "*.tmp.gif", "*.tmp.mp4", "host_state/*.tmp")
    leftovers = sorted(p for pattern in patterns for p in out.glob(pattern))
    for path in leftovers:
        path.unlink()
    return leftovers


def _abstract(tree):
    """Shapes, dtypes and shardings: restored arrays land where the template's live (the
    env batch split over the devices of every process, the rest replicated)."""

    def spec(x):
        return (
            jax.ShapeDtypeStruct(x.shape, x.dtype, sharding=getattr(x, "sharding", None)) if hasattr(x, "shape") else x
        )

    return jax.tree.map(spec, tree)


class Checkpoints:
    """orbax checkpoint managers: the latest two under checkpoints/, the best under best/.
    `older_layout(template) -> (older template, convert)` (`ppo.trainer.from_older_layout`)
    reads a checkpoint that does not restore in the template's layout as one written by
    an earlier version."""

    def __init__(self, out: Path, create: bool = True, older_layout=None):
        import orbax.checkpoint as ocp

        self._ocp = ocp
        self.out = out
        self.older_layout = older_layout
        options = dict(create=create, cleanup_tmp_directories=True)
        self.latest = ocp.CheckpointManager(
            (out / "checkpoints").absolute(), options=ocp.CheckpointManagerOptions(max_to_keep=2, **options)
        )
        self.best = ocp.CheckpointManager(
            (out / "best").absolute(), options=ocp.CheckpointManagerOptions(max_to_keep=1, **options)
        )

    def save(self, manager, step: int, runner) -> None:
        """Save `runner` as `step`, replacing a checkpoint of that step left by a killed
        process (the resumed run computed the same update again)."""
        try:
            if step in manager.all_steps():
                manager.delete(step)
            manager.save(step, args=self._ocp.args.StandardSave(runner), force=True)
            manager.wait_until_finished()
        except OSError as e:
            if e.errno == errno.ENOSPC:
                raise DiskFullError(errno.ENOSPC, "no space left on device", str(manager.directory / str(step))) from e
            raise

    def restore(self, manager, runner_template, step=None):
        step = manager.latest_step() if step is None else step

        def restore(template):
            return manager.restore(step, args=self._ocp.args.StandardRestore(_abstract(template)))

        try:
            return restore(runner_template)
        except Exception as error:  # orbax raises many types for a tree it cannot match
            if self.older_layout is None:
                raise
            older, convert = self.older_layout(runner_template)
            try:
                restored = restore(older)
            except Exception:
                raise error from None  # not the older layout either: the first reason stands
            return convert(restored)

    def restore_latest_good(self, manager, runner_template, set_aside=True):
        """(step, runner) of the newest checkpoint of `manager` that restores; damaged
        ones newer than it are named in a warning and (with `set_aside`) moved to
        `damaged/`. (None, None) when the manager has no checkpoint; `RunFolderError`
        when none restores."""
        steps = sorted(manager.all_steps(), reverse=True)
        failures = []
        for step in steps:
            try:
                runner = self.restore(manager, runner_template, step)
            except Exception as e:  # orbax raises many types for unreadable files
                failures.append((step, _first_line(e)))
                continue
            for bad, reason in failures:
                where = manager.directory / str(bad)
                if set_aside:
                    self._set_aside(manager, bad)
                print(
                    f"warning: checkpoint {where} is damaged ({reason})"
                    + (f"; moved to {self.out / 'damaged'}" if set_aside else "")
                    + f"; using step {step}",
                    file=sys.stderr,
                )
            return step, runner
        if failures:
            detail = "; ".join(f"step {s}: {r}" for s, r in failures)
            raise RunFolderError(
                f"no usable checkpoint in {manager.directory} (damaged, or written by an incompatible version of ceril_jax): {detail}"
            )
        return None, None

    def _set_aside(self, manager, step: int) -> None:
        damaged = self.out / "damaged"
        damaged.mkdir(exist_ok=True)
        shutil.move(str(manager.directory / str(step)), str(damaged / f"{manager.directory.name}-{step}"))
        manager.reload()


def encode_host_state(tree) -> bytes:
    """A host env's saved state (nested dicts and lists of numbers, strings, None, NumPy
    arrays and scalars, bytes) as JSON: data a reader decodes without running code."""

    def encode(x):
        if isinstance(x, dict):
            return {"dict": [[encode(k), encode(v)] for k, v in x.items()]}
        if isinstance(x, (list, tuple)):
            return {"list" if isinstance(x, list) else "tuple": [encode(v) for v in x]}
        if isinstance(x, bytes):
            return {"bytes": base64.b64encode(x).decode()}
        if isinstance(x, (np.ndarray, np.generic)):
            a = np.asarray(x)
            return {"array": base64.b64encode(a.tobytes()).decode(), "dtype": a.dtype.str, "shape": list(a.shape),
                    "scalar": isinstance(x, np.generic)}  # fmt: skip
        if x is None or isinstance(x, (bool, int, float, str)):
            return {"value": x}
        raise TypeError(f"host state holds a {type(x).__name__}, which is not data")

    return json.dumps(encode(tree)).encode()


def decode_host_state(data: bytes):
    """`encode_host_state`'s tree back; ValueError for anything else."""

    def decode(x):
        if not isinstance(x, dict) or len(x.keys() - {"dtype", "shape", "scalar"}) != 1:
            raise ValueError(f"not an encoded host state: {str(x)[:80]}")
        if "dict" in x:
            return {decode(k): decode(v) for k, v in x["dict"]}
        if "list" in x or "tuple" in x:
            items = [decode(v) for v in x.get("list", x.get("tuple"))]
            return items if "list" in x else tuple(items)
        if "bytes" in x:
            return base64.b64decode(x["bytes"])
        if "array" in x:
            dtype = np.dtype(x["dtype"])
            if dtype.hasobject:
                raise ValueError("an object array is not data")
            a = np.frombuffer(base64.b64decode(x["array"]), dtype).reshape(x["shape"]).copy()
            return a[()] if x["scalar"] else a
        return x["value"]

    try:
        return decode(json.loads(data))
    except (UnicodeDecodeError, json.JSONDecodeError, KeyError, TypeError) as e:
        raise ValueError(f"not an encoded host state ({type(e).__name__}: {e})") from None


def _first_line(error: Exception) -> str:
    lines = [line.strip() for line in str(error).splitlines() if line.strip()]
    return f"{type(error).__name__}: {lines[0][:200]}" if lines else type(error).__name__
