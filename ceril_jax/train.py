"""Train an agent: `python -m ceril_jax.train env=cartpole model=ceril seed=0 out=runs/NAME`.

Writes to `out`: config.yaml, metrics.csv (one row per update), TensorBoard scalars
(tb/), orbax checkpoints (checkpoints/, best/), evals.json, eval.json and curve.png.
Without `out=` a new folder `runs/<env>_<model>_<n>` is numbered; a folder that already
holds a run is refused. `resume=runs/NAME` continues from the last good checkpoint;
SIGINT / SIGTERM save one and exit; a NaN loss or a full disk stops the run, naming the
update or the file, with the last good checkpoint kept (ceril_jax.run_folder).
"""

from __future__ import annotations

import csv
import dataclasses
import io
import json
import os
import signal
import sys
import time
from pathlib import Path

import jax
import numpy as np

from ceril_jax import config as C
from ceril_jax import plots, sim, viz
from ceril_jax.ppo.devices import check, mesh_devices
from ceril_jax.run_folder import (
    Checkpoints,
    DiskFullError,
    RunFolderError,
    atomic_write,
    check_fresh,
    numbered_folder,
    remove_temporaries,
)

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


def _read_rows(path: Path) -> list[dict]:
    if not path.exists():
        return []
    with open(path) as f:
        return [{k: float(v) for k, v in row.items()} for row in csv.DictReader(f)]


def _csv_text(rows: list[dict]) -> str:
    buf = io.StringIO()
    writer = csv.DictWriter(buf, fieldnames=METRIC_KEYS)
    writer.writeheader()
    for row in rows:
        writer.writerow({k: row[k] for k in METRIC_KEYS})
    return buf.getvalue()


# Options a resumed run may change: when it ends, how often it logs and evaluates. The
# rest would change the program or its numbers.
RESUMABLE = (
    "total_steps",
    "eval_every",
    "eval_episodes",
    "eval_deterministic",
    "updates_per_chunk",
    "tb_video_decisions",
    "devices",
    "distributed.coordinator",
    "distributed.num_processes",
    "distributed.process_id",
)


def _coordinated(argv: list[str]) -> bool:
    """Whether this process is one of several (then the run folder is never numbered)."""
    given = [a.split("=", 1)[1] for a in argv if a.startswith("distributed.coordinator=")]
    return bool((given and given[-1]) or os.environ.get("JAX_COORDINATOR_ADDRESS"))


def load_config(argv: list[str], numbered: bool = True) -> C.TrainConfig:
    """The CLI config, or for `resume=DIR` the saved one with the `RESUMABLE` overrides;
    without `out=`, a new numbered folder `runs/<env>_<model>_<n>` (when `numbered`)."""
    resume = [a.split("=", 1)[1] for a in argv if a.startswith("resume=")]
    if not resume or not resume[0]:
        cfg = C.parse(argv)
        if not cfg.out and numbered:
            cfg = dataclasses.replace(cfg, out=str(numbered_folder(Path("runs"), f"{cfg.env}_{cfg.model}")))
        return cfg
    from omegaconf import OmegaConf

    folder = resume[0]
    path = Path(folder) / "config.yaml"
    if not path.exists():
        raise RunFolderError(f"resume={folder!r} is invalid: {path} does not exist")
    try:
        saved = C.from_dict(OmegaConf.to_container(OmegaConf.load(path)))
    except Exception as e:
        raise RunFolderError(
            f"resume={folder!r} is invalid: {path} was written by an incompatible version of ceril_jax ({e})"
        ) from None
    extra = [a for a in argv if not a.startswith("resume=")]
    for a in extra:
        key = a.split("=", 1)[0]
        if key not in RESUMABLE:
            raise ValueError(
                f"{key}={a.split('=', 1)[-1]!r} cannot change on resume (it would change the run's program or numbers): "
                f"allowed keys on resume are {list(RESUMABLE)}; start a new run with a new out= instead"
            )
    cfg = C.parse(extra, base=saved)
    return dataclasses.replace(cfg, resume=folder, out=folder)


def run(cfg: C.TrainConfig, progress: bool = True, observation_transform=None) -> dict:
    """Train `cfg` into its run folder (resuming where `cfg.resume` says); the summary
    that `eval.json` holds. `observation_transform`: see `ppo.trainer.make_train`."""
    from omegaconf import OmegaConf
    from tensorboardX import SummaryWriter
    from tqdm import tqdm

    from ceril_jax.evaluate import film_episode, make_film, still
    from ceril_jax.ppo.trainer import make_train

    out = Path(cfg.out)
    if not cfg.resume:
        check_fresh(out)  # before anything is written or compiled
    # Several processes: each checks the folder, then process 0 alone writes the files
    # (orbax coordinates the checkpoints itself).
    primary = jax.process_index() == 0
    write = atomic_write if primary else lambda path, data: None
    if jax.process_count() > 1:
        from jax.experimental import multihost_utils

        multihost_utils.sync_global_devices(f"ceril_jax: {out} checked")
    out.mkdir(parents=True, exist_ok=True)
    for leftover in remove_temporaries(out) if primary else ():
        print(f"warning: removed {leftover}, left by an interrupted write", file=sys.stderr)
    write(out / "config.yaml", OmegaConf.to_yaml(OmegaConf.create(C.to_dict(cfg))))
    trainer = make_train(cfg, observation_transform)
    ckpt = Checkpoints(out)
    runner = trainer.init(jax.random.PRNGKey(cfg.seed))
    devices = {
        "backend": jax.default_backend(),
        "devices": [str(d) for d in mesh_devices(cfg.devices)],
        "processes": jax.process_count(),
    }
    print(f"training on {devices['backend']}: {', '.join(devices['devices'])}", file=sys.stderr)
    rows, evals = [], []
    step, restored = ckpt.restore_latest_good(ckpt.latest, runner) if cfg.resume else (None, None)
    if step is not None:
        runner = restored
        done_updates = int(runner.update)
        rows = [r for r in _read_rows(out / "metrics.csv") if r["update"] <= done_updates]
        evals_path = out / "evals.json"
        evals = (
            [e for e in json.loads(evals_path.read_text()) if e["update"] <= done_updates]
            if evals_path.exists()
            else []
        )
    wall_offset = rows[-1]["wall_s"] if rows else 0.0
    writer = SummaryWriter(str(out / "tb")) if primary else _Quiet()
    host_env = trainer.env.base.host_backed
    film = make_film(trainer, cfg.tb_video_decisions) if cfg.tb_video_decisions and not host_env else None

    stop = {"signal": None}

    def on_signal(signum, _frame):
        stop["signal"] = signum

    old_handlers = {s: signal.signal(s, on_signal) for s in (signal.SIGINT, signal.SIGTERM)}
    eval_key = jax.random.PRNGKey(cfg.seed + 1_000_003)  # evaluation envs get their own seeds
    bar = tqdm(
        total=cfg.total_steps,
        initial=int(rows[-1]["env_steps"]) if rows else 0,
        unit="step",
        disable=not (progress and primary),
        dynamic_ncols=True,
    )
    t0 = time.perf_counter()
    chunk = 0
    status = "finished"
    saved = step  # the update of the newest checkpoint on disk
    try:
        while (rows[-1]["env_steps"] if rows else 0.0) < cfg.total_steps:
            t_chunk = time.perf_counter()
            try:
                new_runner, metrics = trainer.train_chunk(runner)
                metrics = jax.device_get(metrics)
            except Exception as e:  # e.g. a host-bridged env raised: keep what was learnt
                status = _stop_on_error(e, ckpt, runner)
                break
            if not np.all(np.isfinite(metrics["loss"])):
                bad = int(runner.update) + int(np.argmin(np.isfinite(metrics["loss"]))) + 1
                status = (
                    f"stopped: NaN loss at update {bad}; the last good checkpoint (update {int(runner.update)}) is kept"
                )
                print(f"error: {status}", file=sys.stderr)
                break
            runner = new_runner
            elapsed = time.perf_counter() - t_chunk
            steps_done = rows[-1]["env_steps"] if rows else 0.0
            for i in range(cfg.updates_per_chunk):
                steps_done += float(metrics["env_steps"][i])
                row = {k: float(metrics[k][i]) for k in metrics if k in METRIC_KEYS}
                row.update(
                    update=int(runner.update) - cfg.updates_per_chunk + i + 1,
                    env_steps=steps_done,
                    wall_s=wall_offset + time.perf_counter() - t0,
                    steps_per_s=float(np.sum(metrics["env_steps"])) / elapsed,
                )
                rows.append(row)
                for k, v in row.items():
                    if k != "update":
                        writer.add_scalar(k, v, int(row["env_steps"]))
            write(out / "metrics.csv", _csv_text(rows))
            chunk += 1
            last = steps_done >= cfg.total_steps
            if chunk % cfg.eval_every == 0 or last:
                try:
                    evals.append(_evaluate(trainer, runner, eval_key, rows[-1]))
                except Exception as e:
                    status = _stop_on_error(e, ckpt, runner)
                    break
                writer.add_scalar("eval_return", evals[-1]["mean_return"], int(rows[-1]["env_steps"]))
                if film is not None:
                    key = jax.random.fold_in(eval_key, int(runner.update))
                    filmed = film_episode(trainer, runner.params, key, film=film)
                    picture = still(trainer, filmed, viz.scale_for((cfg.sim.height, cfg.sim.width), 160))
                    writer.add_image("eval_video", picture, int(rows[-1]["env_steps"]), dataformats="HWC")
                if evals[-1]["mean_return"] >= max(e["mean_return"] for e in evals):
                    ckpt.save(ckpt.best, int(runner.update), runner)
                write(out / "evals.json", json.dumps(evals, indent=1))
                if primary:
                    plots.run_curve(evals, out / "curve.png", cfg.env, f"{cfg.env} / {cfg.model} / seed {cfg.seed}")
            ckpt.save(ckpt.latest, int(runner.update), runner)
            saved = int(runner.update)
            recent = [r["episode_return"] for r in rows[-cfg.updates_per_chunk :] if r["episodes"] > 0]
            bar.update(int(np.sum(metrics["env_steps"])))
            bar.set_postfix(
                ret=f"{np.mean(recent):.1f}" if recent else "-",
                sps=f"{rows[-1]['steps_per_s']:.0f}",
                eval=f"{evals[-1]['mean_return']:.1f}" if evals else "-",
            )
            if stop["signal"] is not None:
                status = f"interrupted by signal {stop['signal']}: checkpoint saved at update {int(runner.update)}"
                break
    except DiskFullError as e:
        status = _disk_full(e, saved)
    finally:
        bar.close()
        writer.close()
        for s, h in old_handlers.items():
            signal.signal(s, h)
    summary = {"status": status, "updates": int(runner.update)}
    if status == "finished":
        final = (
            evals[-1]
            if evals and evals[-1]["update"] == int(runner.update)
            else _evaluate(trainer, runner, eval_key, rows[-1])
        )
        best = max(evals, key=lambda e: e["mean_return"]) if evals else final
        summary.update(
            mean_return=final["mean_return"],
            std_return=final["std_return"],
            episodes=cfg.eval_episodes,
            env_steps=final["env_steps"],
            wall_s=rows[-1]["wall_s"],
            best_mean_return=best["mean_return"],
            best_env_steps=best["env_steps"],
            **devices,
        )
        try:
            write(out / "eval.json", json.dumps(summary, indent=1))
        except DiskFullError as e:
            summary["status"] = _disk_full(e, saved)
    print(json.dumps(summary))
    return summary


class _Quiet:
    """TensorBoard's writer on processes other than 0: logs nothing."""

    def __getattr__(self, name):
        return lambda *args, **kwargs: None


def _disk_full(error: DiskFullError, saved) -> str:
    kept = (
        f"the last good checkpoint (update {saved}) is kept" if saved is not None else "no checkpoint had been written"
    )
    status = f"stopped: no space left on device writing {error.filename}; {kept}"
    print(f"error: {status}", file=sys.stderr)
    return status


def _stop_on_error(error: Exception, ckpt, runner) -> str:
    """Save `runner` (the last good state) and say why the run stopped."""
    lines = [line for line in str(error).splitlines() if line.strip()]
    # A host env's own message (it names the env and the step) is the useful line of
    # the runtime error that carries it out of the compiled program.
    reason = next((line for line in lines if "raised during step" in line), lines[0] if lines else type(error).__name__)
    ckpt.save(ckpt.latest, int(runner.update), runner)  # runner: the state before the failed chunk
    status = f"stopped: {reason.strip()}; checkpoint saved at update {int(runner.update)}"
    print(f"error: {status}", file=sys.stderr)
    return status


def _evaluate(trainer, runner, key, row) -> dict:
    update = int(runner.update)
    returns = np.asarray(trainer.evaluate(runner.params, jax.random.fold_in(key, update)))
    return {
        "update": update,
        "env_steps": row["env_steps"],
        "mean_return": float(returns.mean()),
        "std_return": float(returns.std()),
        "wall_s": row["wall_s"],
    }


def start_processes(cfg: C.TrainConfig) -> None:
    """Join the other processes of a multi-process run (`distributed.*`, or the cluster's
    variables with coordinator=auto, or JAX_COORDINATOR_ADDRESS), before JAX starts."""
    d = cfg.distributed
    address = d.coordinator or os.environ.get("JAX_COORDINATOR_ADDRESS", "")
    if not address:
        return
    if not cfg.out:
        raise ValueError("out= is required with several processes: every process must write to the same run folder")
    jax.config.update("jax_cpu_collectives_implementation", "gloo")  # CPU processes talk through gloo
    if address == "auto":
        jax.distributed.initialize()
    else:
        jax.distributed.initialize(address, d.num_processes or None, d.process_id if d.process_id >= 0 else None)


def check_devices(cfg: C.TrainConfig) -> None:
    """The device count against this machine and the env batch, before anything compiles."""
    check(cfg.devices, cfg.ppo.num_envs)
    if len(mesh_devices(cfg.devices)) > 1 and sim.is_bridged(cfg.env):
        raise ValueError(
            f"env={cfg.env!r} runs on the host through the gymnasium bridge, on one device of one process: "
            "give devices=1 (and no distributed.coordinator)"
        )


def usage() -> str:
    lines = [__doc__.strip(), "", "keys (key=value; `preset=best` sets some per env, see README):"]
    for name, default, doc in C.keys():
        lines.append(f"  {name}={C.show_value(default)}\n      {doc}")
    return "\n".join(lines)


def main(argv: list[str]) -> int:
    if any(a in ("-h", "--help") for a in argv):
        print(usage())
        return 0
    try:
        cfg = load_config(argv, numbered=not _coordinated(argv))
        start_processes(cfg)
        check_devices(cfg)
        print(f"run folder: {cfg.out}", file=sys.stderr)
        summary = run(cfg, progress=sys.stderr.isatty() or os.environ.get("CERIL_PROGRESS") == "1")
    except ValueError as e:  # bad options, or a run folder that cannot be used as asked
        print(f"error: {e}", file=sys.stderr)
        return 2
    return 0 if summary["status"].startswith(("finished", "interrupted")) else 1


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
