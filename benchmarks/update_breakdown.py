"""Where a training run's time goes: one PPO update split into its rollout and its learning, and the evaluation.

    python benchmarks/update_breakdown.py [env=cartpole] [models=ceril,state] [repeats=5] [trainer key=value ...]

At each model's preset (with the overrides given), after compilation, medians of
`repeats` timings of:

- the update: the trainer's jitted chunk of one PPO update (rollout, GAE, every epoch);
  each timing continues from the runner the last one returned (a host-bridged env's
  state can be stepped once), as the rollout's do;
- the rollout alone (`Trainer.rollout`, jitted: physics, rendering, events and the
  encoder's forward pass, decision by decision);
- one evaluation decision of the `eval_episodes` greedy envs (the evaluation's env loop, `run_episodes`, 100
  of them in a `lax.scan`), from which the cost of an evaluation whose episodes all run
  to the env's step limit follows.

Learning (GAE and the epochs) is the update less its rollout. The last columns put one
evaluation of full-length episodes against the updates between two evaluations (the
budget's updates over `eval_points`), which is what a run at that preset adds on top of
its updates.
"""

from __future__ import annotations

import dataclasses
import sys
from dataclasses import dataclass

import jax

from ceril_jax import cli
from ceril_jax import config as C
from ceril_jax.ppo.trainer import make_policy, make_train, run_episodes
from ceril_jax.timing import TrainerOptions, machine, median_seconds, median_seconds_chained

EVAL_DECISIONS = 100


def breakdown(cfg: C.TrainConfig, repeats: int, updates_between_evals: float) -> dict:
    trainer = make_train(cfg)
    runner = trainer.init(jax.random.PRNGKey(0))
    chunk = jax.jit(trainer.train_chunk).lower(runner).compile()
    runner, _ = jax.block_until_ready(chunk(runner))  # time from a state past init
    update_s, runner = median_seconds_chained(chunk, runner, repeats)
    rollout = jax.jit(trainer.rollout)
    runner, _ = jax.block_until_ready(rollout(runner))  # compiled
    rollout_s, runner = median_seconds_chained(rollout, runner, repeats)

    n = cfg.eval_episodes

    @jax.jit
    def eval_decisions(policy_params, key):  # the evaluation's env loop for a fixed count of decisions
        policy = make_policy(trainer.setup, policy_params, cfg.eval_deterministic)
        return run_episodes(trainer.setup, policy, key, n, EVAL_DECISIONS, record=lambda *_: {})[0]

    eval_s = median_seconds(eval_decisions, runner.policy_params, jax.random.PRNGKey(1), repeats=repeats)
    eval_s /= EVAL_DECISIONS
    full_eval_s = eval_s * trainer.max_decisions
    decisions = cfg.ppo.num_envs * cfg.ppo.num_steps
    return dict(
        decisions_per_s=decisions / update_s,
        update_s=update_s,
        rollout_s=rollout_s,
        learn_s=update_s - rollout_s,
        eval_decision_ms=1e3 * eval_s,
        full_eval_s=full_eval_s,
        between_evals_s=updates_between_evals * update_s,
    )


@dataclass(frozen=True)
class Options(TrainerOptions):
    models: tuple[str, ...] = ("ceril", "state")
    """the models timed, comma-separated"""
    repeats: int = 5
    """timings of each part (their median is printed)"""


def main(argv: list[str]) -> int:
    return cli.run(benchmark, Options, __doc__, argv, rest="overrides")


def benchmark(args: Options) -> None:
    print(machine())
    print(f"# env={args.env}, each model at its preset {' '.join(args.overrides)}, medians of {args.repeats}")
    print(
        "| model | decisions/s | update s | rollout s (share) | learning s (share) | eval decision ms "
        "| full-length evaluation s | updates between evaluations s |"
    )
    print("|---|---|---|---|---|---|---|---|")
    presets = args.configs()
    for name, preset in presets.items():
        cfg = dataclasses.replace(preset, updates_per_chunk=1)
        decisions = preset.ppo.num_envs * preset.ppo.num_steps  # an update's (fixed intervals)
        r = breakdown(cfg, args.repeats, preset.total_steps / decisions / preset.eval_points)
        u = r["update_s"]
        print(
            f"| {name} | {r['decisions_per_s']:,.0f} | {u:.3f} | {r['rollout_s']:.3f} ({r['rollout_s'] / u:.0%}) "
            f"| {r['learn_s']:.3f} ({r['learn_s'] / u:.0%}) | {r['eval_decision_ms']:.2f} "
            f"| {r['full_eval_s']:.1f} | {r['between_evals_s']:.1f} |",
            flush=True,
        )


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
