"""Per-component projection error of a trained run's encoder on its own policy's rollouts.

    python experiments/projection_error.py run=runs/NAME [checkpoint=best|latest] [rollouts=3]

Restores the checkpoint, runs `rollouts` training rollouts (num_envs x num_steps
decisions each) with that policy, and compares the projection head's estimate with the
physics state mu at each observation: mean absolute error per component, the
component's spread, their ratio, the correlation of estimate and truth, and the
autocorrelation of the error one decision apart within an episode (independent noise:
near 0; a persistent error: near 1), and how much of the error a lag explains: the least-
squares line error_t = a (mu_t - mu_{t-1}) + b within an episode (an estimate that trails
the state by L decisions: a = -L), its slope `a` and the share of the error's variance it
explains (R^2, the squared correlation); then the scale and sparsity of the features.
"""

from __future__ import annotations

import sys
from dataclasses import dataclass
from functools import partial
from pathlib import Path

import jax
import numpy as np

from ceril_jax import cli
from ceril_jax.cli import check
from ceril_jax.evaluate import load_run
from ceril_jax.ppo import normalize as running
from ceril_jax.ppo import trainer as T


@dataclass(frozen=True)
class Options:
    run: str = ""
    """a trained run's folder"""
    checkpoint: str = "latest"
    """its checkpoint: `best` or `latest`"""
    rollouts: int = 3
    """training rollouts (num_envs x num_steps decisions each)"""

    def __post_init__(self):
        check(
            bool(self.run) and (Path(self.run) / "config.yaml").exists(),
            "run",
            self.run,
            "a run folder (run=runs/NAME)",
        )
        check(self.checkpoint in ("best", "latest"), "checkpoint", self.checkpoint, "['best', 'latest']")
        check(self.rollouts >= 1, "rollouts", self.rollouts, "integers >= 1")


def main(argv: list[str]) -> int:
    return cli.run(benchmark, Options, __doc__, argv)


def benchmark(args: Options) -> None:
    setup, runner = load_run(Path(args.run), args.checkpoint)
    rollout = jax.jit(partial(T.rollout, setup))
    agent = setup.agent

    def flat(x):
        return x.reshape((-1,) + x.shape[2:])

    errors, targets, estimates, features, successive, lags = [], [], [], [], [], []
    for _ in range(args.rollouts):
        runner, traj = rollout(runner)
        out = agent.apply(
            runner.params, flat(traj.obs), jax.tree.map(flat, traj.carry), flat(traj.reset), flat(traj.valid)
        )
        mu = np.asarray(flat(traj.physics))
        estimate = np.asarray(running.projection_in_mu_units(runner.normalizer, out.projection))
        errors.append(np.abs(estimate - mu))
        targets.append(mu)
        estimates.append(estimate)
        features.append(np.asarray(out.features))
        # Signed error at decisions k and k+1 of the same episode ([T, E] layout).
        signed = (estimate - mu).reshape(traj.physics.shape)
        same_episode = np.asarray(traj.done)[:-1] == 0
        successive.append((signed[:-1][same_episode], signed[1:][same_episode]))
        step = np.diff(np.asarray(traj.physics), axis=0)  # mu_t - mu_{t-1}, t = 1.. ([T-1, E, d])
        lags.append((step[same_episode], signed[1:][same_episode]))
    error, mu, f = np.concatenate(errors), np.concatenate(targets), np.concatenate(features)
    estimate = np.concatenate(estimates)
    now, then = (np.concatenate(x) for x in zip(*successive))
    step, later = (np.concatenate(x) for x in zip(*lags))
    print(f"# {args.run} ({args.checkpoint}, update {int(runner.update)}), {len(mu)} decisions")
    print(
        "| component | mean abs error | std of mu | error / std | corr(estimate, mu) | error autocorr (1 decision)"
        " | lag fit a | error variance the lag explains |"
    )
    print("|---|---|---|---|---|---|---|---|")
    for i, (e, s) in enumerate(zip(error.mean(0), mu.std(0))):
        corr = np.corrcoef(estimate[:, i], mu[:, i])[0, 1]
        auto = np.corrcoef(now[:, i], then[:, i])[0, 1]
        lag_corr = np.corrcoef(step[:, i], later[:, i])[0, 1]
        a, explained = lag_corr * later[:, i].std() / max(step[:, i].std(), 1e-12), lag_corr**2
        print(
            f"| {i} | {e:.4f} | {s:.4f} | {e / max(s, 1e-8):.3f} | {corr:.3f} | {auto:.3f} | {a:.2f} | {explained:.2f} |"
        )
    print(
        f"features: mean {f.mean():.3f}, median per-unit std {np.median(f.std(0)):.3f}, exact zeros {np.mean(f == 0):.2f}"
    )


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
