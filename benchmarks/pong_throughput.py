"""Pong training throughput (decisions/s) at each model's preset, optionally beside another checkout.

    python benchmarks/pong_throughput.py [models=ceril,state] [repeats=3] [rounds=2] [baseline=DIR] [trainer key=value ...]

Per model, at its Pong preset with the overrides given (one update per chunk): the
trainer's chunk is compiled and run once, then timed `repeats` times, each call from
the runner the last one returned (a host-bridged env's state can be stepped once); then
the rollout alone (`Trainer.rollout`, jitted) the same way, with the host's own share
(the emulators' `HostVector.step` calls, timed inside the callback). Learning is the
update less its rollout. Printed: decisions/s of the update (the training rate between
evaluations) and of the rollout, as medians; then, for this tree, the work an update
does counted per phase (the frames' resize as the matmuls it is, the encoder's forward
passes in the rollout, its training passes at three times a forward pass each) and the
rate the device part of the update reaches (the update less the host's time), beside
this machine's matmul rate measured in the same run.

With `baseline=DIR` (a checkout of another commit, e.g. `git worktree add /tmp/base
COMMIT`), each model is timed in subprocesses, this tree and DIR in turn for `rounds`
rounds (each subprocess compiles, then times), so that both see the same state of the
machine; the table gives each tree's median over its rounds and their ratio.
"""

from __future__ import annotations

import json
import sys
import time
from dataclasses import dataclass
from pathlib import Path

from ceril_jax import cli
from ceril_jax.cli import check

ROOT = Path(__file__).resolve().parent.parent
WORKER = "--worker"


def config_words(model: str, overrides: list[str]) -> list[str]:
    return ["env=pong", f"model={model}", "updates_per_chunk=1", *overrides]


def time_model(model: str, overrides: list[str], repeats: int) -> dict:
    """Decisions/s of one model's update and rollout in this process's ceril_jax."""
    import jax
    import numpy as np

    from ceril_jax import config as C
    from ceril_jax.ppo.trainer import make_train

    cfg = C.parse(config_words(model, overrides))
    trainer = make_train(cfg)
    runner = trainer.init(jax.random.PRNGKey(0))
    rollout = jax.jit(trainer.rollout)

    def chained(fn, runner):
        # ceril_jax.timing.median_seconds_chained, written out: a `baseline` checkout may
        # predate it (this function runs in that checkout's ceril_jax).
        runner = jax.block_until_ready(fn(runner))[0]  # compiled, and past init
        times = []
        for _ in range(repeats):
            t0 = time.perf_counter()
            runner = jax.block_until_ready(fn(runner))[0]
            times.append(time.perf_counter() - t0)
        return float(np.median(times)), runner

    update_s, runner = chained(trainer.train_chunk, runner)
    (host,) = trainer.env.base.hosts.values()  # the training envs' host vector
    step, host_seconds = host.step, []

    def timed_step(*args):
        t0 = time.perf_counter()
        out = step(*args)
        host_seconds.append(time.perf_counter() - t0)
        return out

    host.step = timed_step
    rollout_s, _ = chained(rollout, runner)
    host_s = (sum(host_seconds) - sum(host_seconds[: cfg.ppo.num_steps])) / repeats  # less the warm-up call's
    decisions = cfg.ppo.num_envs * cfg.ppo.num_steps
    result = dict(model=model, update_s=update_s, rollout_s=rollout_s, host_s=host_s, decisions=decisions)
    return {**result, **flops_per_update(cfg, trainer)} if hasattr(trainer.env.base, "_resize_ops") else result


def flops_per_update(cfg, trainer) -> dict:
    """GFLOP an update does, by phase: the resize of the rollout's frames (as the dense
    matmuls it runs), the encoder's forward passes in the rollout, its training passes
    (3x a forward pass: forward and backward)."""
    from ceril_jax.timing import encoder_flops

    decisions, env = cfg.ppo.num_envs * cfg.ppo.num_steps, trainer.env.base
    h, w = env._raw_shape[:2]
    rows, cols = env._resize_ops
    channels = 1 if len(env._raw_shape) == 2 else 3
    per_frame = 2 * channels * ((h * w * cols.shape[0]) if cols is not None else 0)
    per_frame += (
        2 * channels * ((cols.shape[0] if cols is not None else w) * h * rows.shape[0] if rows is not None else 0)
    )
    forward = encoder_flops(cfg, trainer.model)
    split = trainer.model.module.separate_encoder_update
    passes = 3 * (cfg.ppo.proj_epochs if split else cfg.ppo.epochs)
    return dict(
        resize_gflop=decisions * cfg.sim.substeps * per_frame / 1e9,
        forward_gflop=decisions * forward / 1e9,
        training_gflop=decisions * passes * forward / 1e9,
    )


def worker(tree: Path, model: str, overrides: list[str], repeats: int) -> dict:
    from ceril_jax.timing import run_in_checkout

    return run_in_checkout(tree, [__file__, WORKER, model, str(repeats), *overrides])


def row(name: str, results: list[dict]) -> tuple[float, float]:
    import numpy as np

    update = float(np.median([r["update_s"] for r in results]))
    rollout = float(np.median([r["rollout_s"] for r in results]))
    d = results[0]["decisions"]
    host = float(np.median([r.get("host_s", np.nan) for r in results]))
    print(
        f"| {name} | {d / update:,.0f} | {update:.3f} | {rollout:.3f} ({rollout / update:.0%}) | {host:.3f} "
        f"| {update - rollout:.3f} | {d / rollout:,.0f} |",
        flush=True,
    )
    return d / update, d / rollout


def flop_rows(name: str, results: list[dict], matmul: float) -> None:
    """The update's work by phase and the device part's rate (see the module)."""
    import numpy as np

    if "resize_gflop" not in results[0]:
        return
    r, update = results[0], float(np.median([r["update_s"] for r in results]))
    host = float(np.median([r["host_s"] for r in results]))
    total = r["resize_gflop"] + r["forward_gflop"] + r["training_gflop"]
    print(
        f"| {name} | {r['resize_gflop']:.1f} | {r['forward_gflop']:.1f} | {r['training_gflop']:.1f} | {total:.1f} "
        f"| {total / (update - host):.1f} | {matmul:.0f} |",
        flush=True,
    )


@dataclass(frozen=True)
class Options:
    models: tuple[str, ...] = ("ceril", "state")
    """the models timed on Pong, comma-separated"""
    repeats: int = 3
    """timed updates (and rollouts) per model and round"""
    rounds: int = 2
    """with `baseline`: alternations of the two trees"""
    baseline: str = ""
    """another checkout, timed in turn with this tree ("": this tree alone)"""
    overrides: tuple[str, ...] = ()
    """any `python -m ceril_jax.train` key=value, for every model (checked on this tree before anything is timed)"""

    def __post_init__(self):
        from ceril_jax import config as C

        for model in self.models:
            C._check(model in C.MODELS, "models", model, str(list(C.MODELS)))
            C.parse(config_words(model, list(self.overrides)))
        check(self.repeats >= 1 and self.rounds >= 1, "repeats/rounds", (self.repeats, self.rounds), ">= 1")
        check(not self.baseline or Path(self.baseline).is_dir(), "baseline", self.baseline, "a checkout's folder")


def main(argv: list[str]) -> int:
    return cli.run(benchmark, Options, __doc__, argv, rest="overrides")


def benchmark(args: Options) -> None:
    from ceril_jax.timing import machine

    print(machine())
    print(f"# pong, each model at its preset {' '.join(args.overrides)}, medians of {args.repeats} timings")
    print("| model (tree) | decisions/s | update s | rollout s (share) | host s | learning s | rollout decisions/s |")
    print("|---|---|---|---|---|---|---|")
    mine = {}
    for model in args.models:
        if not args.baseline:
            mine[model] = [time_model(model, args.overrides, args.repeats)]
            row(model, mine[model])
            continue
        trees = {"baseline": Path(args.baseline).resolve(), "this": ROOT}
        results = {name: [] for name in trees}
        for _ in range(args.rounds):
            for name, tree in trees.items():
                results[name].append(worker(tree, model, args.overrides, args.repeats))
        base, _ = row(f"{model} (baseline {args.baseline})", results["baseline"])
        this, _ = row(f"{model} (this tree)", results["this"])
        print(f"| {model}: this / baseline | {this / base:.2f}x | | | | | |", flush=True)
        mine[model] = results["this"]
    from ceril_jax.timing import matmul_gflops

    matmul = matmul_gflops()
    print(
        "\n| model (this tree) | resize GFLOP | encoder forward GFLOP | encoder training GFLOP | total | device GFLOP/s | matmul GFLOP/s |"
    )
    print("|---|---|---|---|---|---|---|")
    for model, results in mine.items():
        flop_rows(model, results, matmul)


if __name__ == "__main__":
    if sys.argv[1:2] == [WORKER]:  # one model timed in this process (the parent reads its last line)
        print(json.dumps(time_model(sys.argv[2], sys.argv[4:], int(sys.argv[3]))))
    else:
        sys.exit(main(sys.argv[1:]))
