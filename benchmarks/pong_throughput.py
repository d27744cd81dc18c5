"""Pong training throughput (decisions/s) at each model's preset, optionally beside another checkout.

    python benchmarks/pong_throughput.py [models=ceril,state] [repeats=3] [rounds=2] [baseline=DIR] [trainer key=value ...]

Per model, at its Pong preset with the overrides given (one update per chunk): the
trainer's chunk is compiled and run once, then timed `repeats` times, each call from
the runner the last one returned (a host-bridged env's state can be stepped once); then
the rollout alone (`Trainer.rollout`, jitted) the same way. Learning is the update less
its rollout. Printed: decisions/s of the update (the training rate between evaluations)
and of the rollout, as medians.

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
    rollout_s, _ = chained(rollout, runner)
    decisions = cfg.ppo.num_envs * cfg.ppo.num_steps
    return dict(model=model, update_s=update_s, rollout_s=rollout_s, decisions=decisions)


def worker(tree: Path, model: str, overrides: list[str], repeats: int) -> dict:
    from ceril_jax.timing import run_in_checkout

    return run_in_checkout(tree, [__file__, WORKER, model, str(repeats), *overrides])


def row(name: str, results: list[dict]) -> tuple[float, float]:
    import numpy as np

    update = float(np.median([r["update_s"] for r in results]))
    rollout = float(np.median([r["rollout_s"] for r in results]))
    d = results[0]["decisions"]
    print(
        f"| {name} | {d / update:,.0f} | {update:.3f} | {rollout:.3f} ({rollout / update:.0%}) "
        f"| {update - rollout:.3f} | {d / rollout:,.0f} |",
        flush=True,
    )
    return d / update, d / rollout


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
    print("| model (tree) | decisions/s | update s | rollout s (share) | learning s | rollout decisions/s |")
    print("|---|---|---|---|---|---|")
    for model in args.models:
        if not args.baseline:
            row(model, [time_model(model, args.overrides, args.repeats)])
            continue
        trees = {"baseline": Path(args.baseline).resolve(), "this": ROOT}
        results = {name: [] for name in trees}
        for _ in range(args.rounds):
            for name, tree in trees.items():
                results[name].append(worker(tree, model, args.overrides, args.repeats))
        base, _ = row(f"{model} (baseline {args.baseline})", results["baseline"])
        this, _ = row(f"{model} (this tree)", results["this"])
        print(f"| {model}: this / baseline | {this / base:.2f}x | | | | |", flush=True)


if __name__ == "__main__":
    if sys.argv[1:2] == [WORKER]:  # one model timed in this process (the parent reads its last line)
        print(json.dumps(time_model(sys.argv[2], sys.argv[4:], int(sys.argv[3]))))
    else:
        sys.exit(main(sys.argv[1:]))
