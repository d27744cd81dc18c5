"""How accurate must an encoder be? PPO on CartPole's true state with Gaussian noise of
a given size added to what the policy sees, in training and evaluation.

    python experiments/noisy_state.py [scale=1,1,1,1] [seed=0] [steps=300000] [trainer key=value ...]

`scale` multiplies, per component (x, x_dot, theta, theta_dot), the mean absolute
projection error a `model=ceril` run's encoder reached (`error`, by default the
`proj_epochs=3` run's in docs/RESULTS.md). The noise is a fixed function of the state (a
hash of its bits seeds it), so, like an encoder's error, a state seen twice is seen the
same way. Extra `key=value` arguments are trainer overrides (for example `ppo.lr=3e-4`),
so head-side PPO settings can be screened for robustness to an encoder's error at the
cost of a state run. Prints the evaluation returns against env steps, then the best.
"""

from __future__ import annotations

import json
import sys
import tempfile
from dataclasses import dataclass
from pathlib import Path

import jax
import jax.numpy as jnp

from ceril_jax import cli, train
from ceril_jax import config as C
from ceril_jax.cli import check

ENCODER_ERROR = (0.074, 0.135, 0.029, 0.220)  # `proj_epochs=3` seed 0, best checkpoint
# The PPO settings the study's figures in docs/RESULTS.md were measured with (overrides
# given on the command line come after these).
STUDY_PPO = [
    "ppo.num_envs=64", "ppo.num_steps=32", "ppo.lr=1e-3", "ppo.gamma=0.98", "ppo.gae_lambda=0.8",
    "ppo.epochs=4", "ppo.minibatch_size=512", "ppo.anneal_lr=false",
]  # fmt: skip


def noise(std):
    """The true state plus noise of std `std`, seeded by the state's bits."""

    def transform(obs):
        bits = jax.lax.bitcast_convert_type(obs, jnp.uint32)
        key = jax.random.PRNGKey(jnp.sum(bits * jnp.arange(1, obs.shape[-1] + 1, dtype=jnp.uint32)))
        return obs + std * jax.random.normal(key, obs.shape)

    return transform


@dataclass(frozen=True)
class Options:
    scale: tuple[float, ...] = (1.0, 1.0, 1.0, 1.0)
    """the noise's std per component, in units of `error`, comma-separated"""
    error: tuple[float, ...] = ENCODER_ERROR
    """the unit per component: the encoder's error"""
    seed: int = 0
    """the training seed"""
    steps: int = 300_000
    """env steps trained"""
    overrides: tuple[str, ...] = ()
    """any `python -m ceril_jax.train` key=value, on top of the study's PPO settings"""

    def __post_init__(self):
        check(
            len(self.scale) == len(self.error) == 4,
            "scale/error",
            (self.scale, self.error),
            "4 numbers each (CartPole's mu)",
        )
        check(self.steps >= 1, "steps", self.steps, "integers >= 1")
        C.parse(["env=cartpole", "model=state", *STUDY_PPO, *self.overrides])


def main(argv: list[str]) -> int:
    return cli.run(benchmark, Options, __doc__, argv, rest="overrides")


def benchmark(args: Options) -> None:
    overrides = list(args.overrides)
    std = jnp.array(args.scale) * jnp.array(args.error)
    with tempfile.TemporaryDirectory() as out:
        argv = [
            "env=cartpole",
            "model=state",
            *STUDY_PPO,
            f"seed={args.seed}",
            f"total_steps={args.steps}",
            f"out={out}/run",
            *overrides,
        ]
        summary = train.run(train.load_config(argv), progress=False, observation_transform=noise(std))
        if not summary["status"].startswith("finished"):
            sys.exit(f"training {summary['status']}")
        evals = json.loads((Path(out) / "run" / "evals.json").read_text())
    print(f"noise std {[round(float(s), 4) for s in std]}, seed {args.seed}, overrides {overrides}")
    print(
        "evaluations (k env steps: mean return):",
        ", ".join(f"{e['env_steps'] / 1000:.0f}k: {e['mean_return']:.0f}" for e in evals),
    )
    print(f"best {max(e['mean_return'] for e in evals):.1f}")


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
