"""A run folder's files: atomic writes, orbax checkpoints, the rules that keep a run whole,
and `RunRecord`, the files of one run as training writes them (config.yaml, metrics.csv,
evals.json, the checkpoints and host state, eval.json, TensorBoard's log).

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
  the n-th write of that name (`WRITES`; tests/test_run_folder.py kills a run at each).
- Host state is data: JSON with arrays and bytes as base64 (`encode_host_state`); a run
  folder never holds a pickle, so resuming someone else's folder runs none of its code.
"""

from __future__ import annotations

import base64
import csv
import errno
import io
import json
import os
import re
import shutil
import sys
import time
from pathlib import Path

import jax
import numpy as np

from ceril_jax import config as C
from ceril_jax.provenance import trained_by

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


# What orbax raises for a checkpoint it cannot read (a truncated or emptied file: a JSON
# or tensorstore ValueError; a missing one) or cannot match to the template: such a
# checkpoint is damaged or another layout's. Anything else (a transient OSError, a
# MemoryError, a bug) is no sign of damage and keeps its traceback.
UNREADABLE = (ValueError, KeyError, FileNotFoundError, EOFError)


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


def _not_the_wait_for_the_previous_save(record) -> bool:
    """False for orbax's warning that waiting for the previous save took over a second:
    `Checkpoints.save` waits for each save to finish on purpose, and orbax counts that
    wait against the next save, so on a loaded machine the warning would reach the
    screen at every checkpoint."""
    return not record.getMessage().startswith("Waiting for previous save to complete")


class Checkpoints:
    """orbax checkpoint managers: the latest two under checkpoints/, the best under best/.
    `older_layout(template) -> (older template, convert)` (`ppo.trainer.from_older_layout`)
    reads a checkpoint that does not restore in the template's layout as one written by
    an earlier version."""

    def __init__(self, out: Path, create: bool = True, older_layout=None):
        import logging

        import orbax.checkpoint as ocp

        absl_logger = logging.getLogger("absl")  # orbax logs through absl's logger
        if _not_the_wait_for_the_previous_save not in absl_logger.filters:
            absl_logger.addFilter(_not_the_wait_for_the_previous_save)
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
        except UNREADABLE as error:
            if self.older_layout is None:
                raise
            older, convert = self.older_layout(runner_template)
            try:
                restored = restore(older)
            except UNREADABLE:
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
            except UNREADABLE as e:  # known to be damaged (or another version's)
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


# ----------------------------------------------------------------------------- a run's files
METRIC_KEYS = (
    "update",
    "env_steps",
    "decisions",
    "wall_s",
    "episode_return",
    "episode_length",
    "episodes",
    "loss",
    "policy_loss",
    "value_loss",
    "entropy",
    "projection_loss",
    "approx_kl",
    "events_per_frame",
    "dropped_events",
    "steps_per_s",
)
# The metrics that time the run, not its numbers.
CLOCK = ("wall_s", "steps_per_s")


def _read_rows(path: Path) -> list[dict]:
    if not path.exists():
        return []
    with open(path) as f:
        return [{k: int(v) if k == "update" else float(v) for k, v in row.items()} for row in csv.DictReader(f)]


def _csv_text(rows: list[dict]) -> str:
    buf = io.StringIO()
    writer = csv.DictWriter(buf, fieldnames=METRIC_KEYS)
    writer.writeheader()
    for row in rows:
        writer.writerow({k: row[k] for k in METRIC_KEYS})
    return buf.getvalue()


class RunRecord:
    """One run folder of a training program: its metrics rows, evaluations, checkpoints
    and TensorBoard log, and how the run ended (`status`, None while it trains)."""

    def __init__(self, cfg: C.TrainConfig, primary: bool, host=None):
        self.cfg = cfg
        self.out = Path(cfg.out)
        self.primary = primary
        self.host = host  # a host-bridged env, whose host state is saved beside each checkpoint
        self.write = atomic_write if primary else lambda path, data: None
        self.rows: list[dict] = []
        self.evals: list[dict] = []
        self.status: str | None = None
        self.update = 0  # updates done
        self.substeps = 0  # sub-steps done (env steps: substeps / N, exactly)
        self.saved = None  # the update of the newest checkpoint on disk
        self.eval_key = evaluation_key(cfg.seed)

    def open(self) -> None:
        from omegaconf import OmegaConf

        from ceril_jax.ppo.trainer import from_older_layout

        self.out.mkdir(parents=True, exist_ok=True)
        for leftover in remove_temporaries(self.out) if self.primary else ():
            print(f"warning: removed {leftover}, left by an interrupted write", file=sys.stderr)
        # The code and CPU of every process that trained the run, oldest first (a resume adds one).
        path = self.out / "config.yaml"
        before = OmegaConf.to_container(OmegaConf.load(path)).get("provenance", []) if self.cfg.resume else []
        self.provenance = before + [trained_by()]
        folders = {k: recorded_folder(getattr(self.cfg, k)) for k in ("out", "resume")}
        saved = {**C.to_dict(self.cfg), **folders, "provenance": self.provenance}
        self.write(path, OmegaConf.to_yaml(OmegaConf.create(saved)))
        self.ckpt = Checkpoints(self.out, older_layout=from_older_layout)

    def restore(self, runner, fresh_episodes=None):
        """The runner to continue from: the last good checkpoint for `cfg.resume` (the
        logs cut back to it), else `runner` itself. A host-bridged env's host state
        saved with that checkpoint is put back (the run goes on exactly); where there is
        none, `fresh_episodes(restored)` gives the runner new episodes."""
        step, restored = self.ckpt.restore_latest_good(self.ckpt.latest, runner) if self.cfg.resume else (None, None)
        if step is not None and self.host is not None:
            restored = self._restore_host(step, restored, fresh_episodes)
        if step is not None:
            runner, self.saved = restored, step
            done = int(runner.update)
            self.rows = [r for r in _read_rows(self.out / "metrics.csv") if r["update"] <= done]
            evals_path = self.out / "evals.json"
            if evals_path.exists():
                self.evals = [e for e in json.loads(evals_path.read_text()) if e["update"] <= done]
            self.draw_curve()  # the killed process may have died before drawing it
        self.update, self.substeps = int(runner.update), int(runner.substeps)
        return runner

    def start(self, t0: float) -> None:
        from tensorboardX import SummaryWriter

        self.t0 = t0 - (self.rows[-1]["wall_s"] if self.rows else 0.0)  # a resumed run's clock goes on
        self.writer = SummaryWriter(str(self.out / "tb")) if self.primary else _Quiet()

    @property
    def env_steps(self) -> float:
        return self.substeps / self.cfg.sim.substeps

    @property
    def training(self) -> bool:
        return self.status is None and self.substeps < self.cfg.total_steps * self.cfg.sim.substeps

    def log_chunk(self, metrics: dict, elapsed: float) -> None:
        """The rows of one chunk of updates (`metrics`: this run's [updates_per_chunk]
        arrays; the updates past the budget, not performed, are not rows)."""
        chunk = int(np.sum(metrics["performed"]))
        for i in range(chunk):
            self.substeps += int(metrics["substeps"][i])
            row = {k: float(metrics[k][i]) for k in metrics if k in METRIC_KEYS}
            row.update(
                update=self.update + i + 1,
                env_steps=self.env_steps,
                wall_s=time.perf_counter() - self.t0,
                steps_per_s=float(np.sum(metrics["env_steps"])) / elapsed,
            )
            self.rows.append(row)
            for k, v in row.items():
                if k != "update":
                    self.writer.add_scalar(k, v, int(row["env_steps"]))
        self.update += chunk
        self.write(self.out / "metrics.csv", _csv_text(self.rows))
        written("metrics.csv")

    def log_evaluation(self, returns: np.ndarray, runner) -> None:
        """An evaluation of the policy in `runner` (this run's): evals.json, the curve,
        and the best checkpoint when it is the best so far."""
        row = self.rows[-1]
        self.evals.append(
            {
                "update": self.update,
                "env_steps": row["env_steps"],
                "mean_return": float(returns.mean()),
                "std_return": float(returns.std()),
                "wall_s": row["wall_s"],
            }
        )
        self.writer.add_scalar("eval_return", self.evals[-1]["mean_return"], int(row["env_steps"]))
        if self.evals[-1]["mean_return"] >= max(e["mean_return"] for e in self.evals):
            self.ckpt.save(self.ckpt.best, self.update, runner)
            written("best")
        self.write(self.out / "evals.json", json.dumps(self.evals, indent=1))
        written("evals.json")
        self.draw_curve()

    def draw_curve(self) -> None:
        from ceril_jax import plots  # it writes through this module's atomic_write

        if self.primary and self.evals:
            cfg = self.cfg
            plots.run_curve(self.evals, self.out / "curve.png", cfg.env, f"{cfg.env} / {cfg.model} / seed {cfg.seed}")
            written("curve.png")

    def evaluation_missing(self, budget: int) -> bool:
        """Whether the evaluation point the run has passed last has no evaluation: a run
        killed after its checkpoint and before its evaluation's writes resumes there."""
        k = C.evaluation_points_reached(self.substeps, budget, self.cfg.eval_points)
        point = C.evaluation_point(k, budget, self.cfg.eval_points)  # its sub-steps
        n = self.cfg.sim.substeps
        return k > 0 and (not self.evals or round(self.evals[-1]["env_steps"] * n) < point)

    def save(self, runner) -> None:
        """The checkpoint of the update done, with the host envs' state written first
        (a kill between the two leaves the older checkpoint with its own host state)."""
        if self.saved == self.update:  # already on disk (a stop right after a checkpoint)
            return
        if self.host is not None:
            self._save_host(runner)
        self.ckpt.save(self.ckpt.latest, self.update, runner)
        written("checkpoint")
        self.saved = self.update
        if self.host is not None:  # the files of checkpoints orbax has removed go too
            kept = {self._host_path(s).name for s in self.ckpt.latest.all_steps()}
            for path in (self.out / "host_state").glob(f"*.process{jax.process_index()}.*"):
                if path.name not in kept:
                    path.unlink()

    def _host_path(self, step: int) -> Path:
        return self.out / "host_state" / f"{step}.process{jax.process_index()}.json"

    def _save_host(self, runner) -> None:
        """The host envs' state of the update done (every process its own envs'), where
        they can save it and it is the state `runner` steps on, as data."""
        saved = self.host.host_state(_first_token(runner))
        if saved is not None:
            (self.out / "host_state").mkdir(exist_ok=True)
            atomic_write(self._host_path(self.update), encode_host_state(saved))
            written("host_state")

    def _restore_host(self, step: int, runner, fresh_episodes):
        path = self._host_path(step)
        if not path.exists():
            older = path.with_suffix(".pkl")  # written before host state was data: never unpickled
            reason = (
                f"its host state {older} is a pickle, which is not read (it could run code)"
                if older.exists()
                else "it cannot save its emulator state"
            )
        else:
            try:
                exact = self.host.restore_host_state(decode_host_state(path.read_bytes()))
            except (ValueError, KeyError) as e:  # a damaged file or another vector's: the episodes start anew
                reason = f"its saved host state {path} is unusable ({type(e).__name__}: {e})"
            else:
                if not exact:
                    print(
                        f"warning: env={self.cfg.env!r}: the episodes go on from the saved emulator state, but ALE "
                        "does not save the action its sticky actions repeat: the first frames may differ from an "
                        "uninterrupted run's",
                        file=sys.stderr,
                    )
                return runner
        print(
            f"warning: env={self.cfg.env!r}: {reason}; the resumed run starts new episodes "
            f"(parameters, optimiser, key and counters restored at update {step})",
            file=sys.stderr,
        )
        return fresh_episodes(runner)

    def stop_on_error(self, fault: Exception, runner) -> None:
        """Save `runner` (the last good state) and say why the run stopped (a host env's
        `HostEnvError`, which names the env and the step)."""
        self.save(runner)
        self.fail(f"stopped: {fault}; checkpoint saved at update {self.update}")

    def fail(self, status: str) -> None:
        self.status = status
        print(f"error: {status}" if status.startswith("stopped") else status, file=sys.stderr)

    def disk_full(self, error: DiskFullError) -> None:
        kept = (
            f"the last good checkpoint (update {self.saved}) is kept"
            if self.saved is not None
            else "no checkpoint had been written"
        )
        self.fail(f"stopped: no space left on device writing {error.filename}; {kept}")

    def summary(self, final_returns, devices: dict) -> dict:
        """eval.json: how the run ended and, when it finished, its final and best
        evaluations (`final_returns()` evaluates the final policy when no evaluation was
        made at the last update)."""
        status = self.status or "finished"
        summary = {"status": status, "updates": self.update}
        if status == "finished":
            if self.evals and self.evals[-1]["update"] == self.update:
                final = self.evals[-1]
            else:
                returns = final_returns()
                final = {"mean_return": float(returns.mean()), "std_return": float(returns.std())}
                final["env_steps"] = self.env_steps
            best = max(self.evals, key=lambda e: e["mean_return"]) if self.evals else final
            summary.update(
                mean_return=final["mean_return"],
                std_return=final["std_return"],
                episodes=self.cfg.eval_episodes,
                env_steps=final["env_steps"],
                wall_s=self.rows[-1]["wall_s"],
                best_mean_return=best["mean_return"],
                best_env_steps=best["env_steps"],
                **devices,
                code=self.provenance,
                # the numbers of its first update, for `ceril_jax.fingerprint` to train again
                first_update={k: v for k, v in self.rows[0].items() if k not in CLOCK},
            )
            try:
                self.write(self.out / "eval.json", json.dumps(summary, indent=1))
                written("eval.json")
            except DiskFullError as e:
                self.disk_full(e)
                summary["status"] = self.status
        return summary


def recorded_folder(folder: str) -> str:
    """How config.yaml records a run folder: relative to the working directory the run
    was started in, or by its name where it lies elsewhere (no path of the machine that
    trained it)."""
    if not folder:
        return folder
    path = Path(folder).absolute()
    return str(path.relative_to(Path.cwd())) if path.is_relative_to(Path.cwd()) else path.name


# The evaluation envs' stream of a seed's key (`fold_in`): no seed's training key.
EVALUATION_STREAM = 1


def evaluation_key(seed: int) -> jax.Array:
    """The key a run's evaluations start from (folded with the update count at each)."""
    return jax.random.fold_in(jax.random.PRNGKey(seed), EVALUATION_STREAM)


def _first_token(runner) -> int:
    """The host-call token of a runner's env states (this process's first; all equal)."""
    from ceril_jax.sim.gym_bridge import HostState

    is_host = lambda x: isinstance(x, HostState)  # noqa: E731 (under the event camera's state too)
    (host,) = [x for x in jax.tree.leaves(runner.env_state, is_leaf=is_host) if is_host(x)]
    return int(np.asarray(host.token.addressable_shards[0].data).ravel()[0])


class _Quiet:
    """TensorBoard's writer on processes other than 0: logs nothing."""

    def __getattr__(self, name):
        return lambda *args, **kwargs: None
