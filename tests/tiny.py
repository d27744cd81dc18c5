"""The small CartPole run that the trainer and CLI tests build on, as `key=value`
arguments: 36 x 36 frames, 2 sub-steps, 4 envs x 8 decisions, a 4-8-8 encoder, one PPO
epoch, an evaluation of 2 episodes after every update. Tests add their own keys after
it (a later key wins); and what the tests read back from a run folder."""

from pathlib import Path

import jax
import numpy as np

TINY = [
    "env=cartpole",
    "sim.height=36",
    "sim.width=36",
    "sim.substeps=2",
    "ppo.num_envs=4",
    "ppo.num_steps=8",
    "ppo.minibatch_size=16",
    "ppo.epochs=1",
    "updates_per_chunk=1",
    "eval_points=1000",
    "total_steps=64",
    "eval_episodes=2",
    "net.channels=[4,8,8]",
    "net.features=16",
    "net.hidden=[16,16]",
    "tb_video_decisions=0",
]


def _numbers(path: Path) -> dict:
    import csv

    with open(path) as f:
        rows = list(csv.DictReader(f))
    return {k: np.array([float(r[k]) for r in rows]) for k in rows[0]}


def _checkpoint(out: Path, step: int | None = None):
    """(step, the saved runner as nested dicts) of a run folder's latest (or `step`'s) checkpoint."""
    import orbax.checkpoint as ocp

    mngr = ocp.CheckpointManager(out.absolute() / "checkpoints")
    step = mngr.latest_step() if step is None else step
    return step, mngr.restore(step)


def _final_params(out: Path, step: int | None = None):
    step, saved = _checkpoint(out, step)
    return step, saved["params"]


def assert_it_trained(out: Path) -> None:
    """The run's updates reached every part: every loss of every update finite, and
    between the two checkpoints kept the heads and (where there is one) the encoder
    changed. Not a test of learning (a few updates of a tiny net): that a preset learns
    is test_ppo.py's `test_ppo_learns_cartpole_from_the_state`, its return against a
    threshold."""
    numbers = _numbers(out / "metrics.csv")
    for key in ("loss", "policy_loss", "value_loss", "entropy", "projection_loss", "approx_kl"):
        assert np.all(np.isfinite(numbers[key])), key
    steps = sorted(int(p.name) for p in (out / "checkpoints").iterdir())
    (_, before), (_, after) = (_final_params(out, s) for s in steps[-2:])
    for part in before["params"]:
        changed = [
            not np.array_equal(a, b)
            for a, b in zip(jax.tree.leaves(before["params"][part]), jax.tree.leaves(after["params"][part]))
        ]
        assert any(changed), f"{part} did not change"
