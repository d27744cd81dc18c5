"""Per-component projection error of a trained run's encoder on its own policy's rollouts.

    python benchmarks/projection_error.py runs/NAME [--checkpoint best|latest] [--rollouts 3]

Restores the checkpoint, runs `--rollouts` training rollouts (num_envs x num_steps
decisions each) with that policy, and compares the projection head's estimate with the
physics state mu at each observation: mean absolute error per component, the
component's spread, and their ratio; then the scale and sparsity of the features.
"""

from __future__ import annotations

import argparse
import os
from pathlib import Path

os.environ.setdefault("JAX_PLATFORMS", "cpu")

import jax
import numpy as np

from ceril_jax.evaluate import load_run


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("run", type=Path)
    parser.add_argument("--checkpoint", choices=("best", "latest"), default="latest")
    parser.add_argument("--rollouts", type=int, default=3)
    args = parser.parse_args()
    trainer, runner = load_run(args.run, args.checkpoint)
    rollout = jax.jit(trainer.rollout)
    agent = trainer.model.module

    def flat(x):
        return x.reshape((-1,) + x.shape[2:])

    errors, targets, features = [], [], []
    for _ in range(args.rollouts):
        runner, traj = rollout(runner)
        out = agent.apply(runner.params, flat(traj.obs), jax.tree.map(flat, traj.carry), flat(traj.reset), flat(traj.valid))
        mu = np.asarray(flat(traj.physics))
        errors.append(np.abs(np.asarray(out.projection) - mu))
        targets.append(mu)
        features.append(np.asarray(out.features))
    error, mu, f = np.concatenate(errors), np.concatenate(targets), np.concatenate(features)
    print(f"# {args.run} ({args.checkpoint}, update {int(runner.update)}), {len(mu)} decisions")
    print("| component | mean abs error | std of mu | error / std |")
    print("|---|---|---|---|")
    for i, (e, s) in enumerate(zip(error.mean(0), mu.std(0))):
        print(f"| {i} | {e:.4f} | {s:.4f} | {e / max(s, 1e-8):.3f} |")
    print(f"features: mean {f.mean():.3f}, median per-unit std {np.median(f.std(0)):.3f}, exact zeros {np.mean(f == 0):.2f}")


if __name__ == "__main__":
    main()
