"""brax's own PPO trainer on a ceril_jax env (`obs="state"`), where the installed JAX allows.

    python benchmarks/brax_ppo.py [env=pendulum] [timesteps=200000]

brax's training wrappers run on ceril_jax's envs (tested). Its PPO trainer calls
`jax.device_put_replicated`, which JAX 0.10 removed: with such a JAX this script says so
and exits without running (status 0), rather than pinning JAX back. brax's PPO samples
continuous actions in [-1, 1], so it runs on Pendulum (torque = 2 x action).
"""

from __future__ import annotations

import sys
import time
from dataclasses import dataclass

import brax
import jax
from brax.envs.base import Wrapper

from ceril_jax import cli, sim
from ceril_jax.cli import check
from ceril_jax.timing import machine


class ScaleAction(Wrapper):
    """brax PPO's actions lie in [-1, 1]; Pendulum's torque range is [-2, 2]."""

    def __init__(self, env, scale: float):
        super().__init__(env)
        self.scale = scale

    def step(self, state, action):
        return self.env.step(state, self.scale * action)


@dataclass(frozen=True)
class Options:
    env: str = "pendulum"
    """the env: `pendulum` (brax's PPO acts in [-1, 1], scaled to its torque)"""
    timesteps: int = 200_000
    """brax PPO's env steps"""

    def __post_init__(self):
        check(self.env == "pendulum", "env", self.env, "['pendulum']")
        check(self.timesteps >= 1, "timesteps", self.timesteps, "integers >= 1")


def main(argv: list[str]) -> int:
    return cli.run(benchmark, Options, __doc__, argv)


def benchmark(args: Options) -> None:
    print(machine())
    print(f"# brax {brax.__version__}")
    if not hasattr(jax, "device_put_replicated"):
        print(
            f"brax {brax.__version__}'s PPO trainer needs jax.device_put_replicated, which JAX {jax.__version__} "
            "no longer has: not run. (It trained a custom brax Env under JAX 0.9.2.)"
        )
        return
    from brax.training.agents.ppo import train as ppo

    env = ScaleAction(sim.make(args.env, substeps=1, obs="state"), 2.0)
    t0 = time.perf_counter()
    _, _, metrics = ppo.train(
        environment=env,
        num_timesteps=args.timesteps,
        episode_length=200,
        num_envs=64,
        batch_size=256,
        num_minibatches=8,
        unroll_length=32,
        num_updates_per_batch=4,
        learning_rate=1e-3,
        discounting=0.9,
        num_evals=5,
        seed=0,
    )
    wall = time.perf_counter() - t0
    print(
        f"brax PPO on {args.env} (obs=state): eval reward {float(metrics['eval/episode_reward']):.1f} "
        f"after {args.timesteps} steps in {wall:.0f} s ({args.timesteps / wall:,.0f} steps/s incl. compile)"
    )


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
