"""Seeds in one program: decisions/s of S seeds vmapped together against one seed alone.

    python benchmarks/seeds_throughput.py [env=cartpole] [models=state,naturecnn_e,ceril] [seeds=3]
                                          [updates=2] [repeats=3] [trainer key=value ...]

Times the trainer's jitted chunk of PPO updates at each model's preset (rollout, events,
GAE, every epoch), after compilation, once for a single seed and once `jax.vmap`ped over
`seeds` seeds (what `python -m ceril_jax.train seeds=0,1,2` and `ceril_jax.table` run),
and prints the decisions/s of both (summed over the seeds) and their ratio, measured side
by side in one run. A ratio above 1 is time saved on a table of seeds.
"""

from __future__ import annotations

import sys
from dataclasses import dataclass

import jax

from ceril_jax import cli
from ceril_jax import config as C
from ceril_jax.ppo.trainer import make_train
from ceril_jax.timing import TrainerOptions, machine, median_seconds
from ceril_jax.train import init_seeds


def decisions_per_s(cfg: C.TrainConfig, seeds: int, repeats: int) -> float:
    trainer = make_train(cfg)
    keys = [jax.random.PRNGKey(s) for s in range(seeds)]
    if seeds == 1:
        chunk, runner = jax.jit(trainer.train_chunk), trainer.init(keys[0])
    else:
        chunk, runner = jax.jit(jax.vmap(trainer.train_chunk)), init_seeds(trainer, keys)
    compiled = chunk.lower(runner).compile()
    jax.block_until_ready(compiled(runner))
    seconds = median_seconds(compiled, runner, repeats=repeats, warmup=False)
    p = cfg.ppo
    return seeds * cfg.updates_per_chunk * p.num_envs * p.num_steps / seconds


@dataclass(frozen=True)
class Options(TrainerOptions):
    models: tuple[str, ...] = ("state", "naturecnn_e", "ceril")
    """the models timed, comma-separated"""
    seeds: int = 3
    """seeds vmapped together"""
    updates: int = 2
    """updates per timed chunk"""
    repeats: int = 3
    """timed chunks (their median is printed)"""


def main(argv: list[str]) -> int:
    return cli.run(benchmark, Options, __doc__, argv, rest="overrides")


def benchmark(args: Options) -> None:
    print(machine())
    print(f"# env={args.env}, each model at its preset, {args.updates} updates per chunk, median of {args.repeats}")
    print(f"| model | 1 seed (decisions/s) | {args.seeds} seeds vmapped (decisions/s, all seeds) | ratio |")
    print("|---|---|---|---|")
    for model, cfg in args.configs(f"updates_per_chunk={args.updates}").items():
        alone = decisions_per_s(cfg, 1, args.repeats)
        together = decisions_per_s(cfg, args.seeds, args.repeats)
        print(f"| {model} | {alone:,.0f} | {together:,.0f} | {together / alone:.2f}x |", flush=True)


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
