"""How accurate must an encoder be? PPO on CartPole's true state with Gaussian noise of
a given size added to what the policy sees, in training and evaluation.

    python experiments/noisy_state.py --scale 1,1,1,1 [--seed 0] [--steps 300000] [key=value ...]

`--scale` multiplies, per component (x, x_dot, theta, theta_dot), the mean absolute
projection error a `model=ceril` run's encoder reached (`--error`, by default the
`proj_epochs=3` run's in docs/RESULTS.md). The noise is a fixed function of the state (a
hash of its bits seeds it), so, like an encoder's error, a state seen twice is seen the
same way. Extra `key=value` arguments are trainer overrides (for example `ppo.lr=3e-4`),
so head-side PPO settings can be screened for robustness to an encoder's error at the
cost of a state run. Prints the evaluation returns against env steps, then the best.
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
from pathlib import Path

import jax
import jax.numpy as jnp

from ceril_jax import train

ENCODER_ERROR = "0.074,0.135,0.029,0.220"  # `proj_epochs=3` seed 0, best checkpoint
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


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--scale", default="1,1,1,1")
    parser.add_argument("--error", default=ENCODER_ERROR)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--steps", type=int, default=300_000)
    parser.add_argument("overrides", nargs="*", help="trainer key=value overrides")
    args = parser.parse_intermixed_args()
    overrides = args.overrides
    parse = lambda text: jnp.array([float(v) for v in text.split(",")])
    std = parse(args.scale) * parse(args.error)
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
    main()
