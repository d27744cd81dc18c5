"""The small CartPole run that the trainer and CLI tests build on, as `key=value`
arguments: 36 x 36 frames, 2 sub-steps, 4 envs x 8 decisions, a 4-8-8 encoder, one PPO
epoch, an evaluation of 2 episodes after every update. Tests add their own keys after
it (a later key wins); what the tests read back from a run folder, and the kill-and-resume
chain the run-folder tests run (`killed_after_each`)."""

import json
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


def metrics_rows(out: Path) -> list[dict]:
    """metrics.csv's rows without its clock columns."""
    import csv

    with open(out / "metrics.csv") as f:
        return [{k: v for k, v in row.items() if k not in ("wall_s", "steps_per_s")} for row in csv.DictReader(f)]


def evaluations(out: Path) -> list[dict]:
    """evals.json without its clock."""
    return [{k: v for k, v in e.items() if k != "wall_s"} for e in json.loads((out / "evals.json").read_text())]


def killed_after_each(tmp_path: Path, args: list[str], faults) -> tuple[Path, Path]:
    """A run of `args` straight, and the same run with its process ended right after each
    of `faults` in turn (the fault injection `CERIL_EXIT_AFTER=<write>:<n>`, the n-th write
    of that name in that process; `first` reads as the update of the straight run's first
    evaluation), each time resumed with `resume=` in a new process, then to its end in
    this one. Checks that the two folders hold the same metrics, evaluations, best
    checkpoint, summary and final parameters (bitwise on CPU); returns both."""
    import os
    import subprocess
    import sys

    from ceril_jax.run_folder import EXIT_AFTER, EXIT_CODE
    from ceril_jax.train import main

    straight, killed = tmp_path / "straight", tmp_path / "killed"
    assert main(args + [f"out={straight}"]) == 0
    first = evaluations(straight)[0]["update"]
    command = [sys.executable, "-m", "ceril_jax.train", *args, f"out={killed}"]
    for fault in faults:
        fault = fault.replace("first", str(first))
        env = dict(os.environ, JAX_PLATFORMS="cpu", **{EXIT_AFTER: fault})
        proc = subprocess.run(command, env=env, capture_output=True, text=True)
        assert proc.returncode == EXIT_CODE, (fault, proc.stderr[-2000:])
        assert fault.startswith("eval.json") == (killed / "eval.json").exists(), fault
        command = [sys.executable, "-m", "ceril_jax.train", f"resume={killed}"]
    assert main([f"resume={killed}"]) == 0
    rows = metrics_rows(killed)
    assert [int(r["update"]) for r in rows] == list(range(1, len(rows) + 1))
    assert rows == metrics_rows(straight)
    assert evaluations(killed) == evaluations(straight)
    a, b = (json.loads((d / "eval.json").read_text()) for d in (straight, killed))
    same = ("status", "mean_return", "std_return", "env_steps", "best_mean_return", "best_env_steps", "updates")
    assert {k: a[k] for k in same} == {k: b[k] for k in same}
    assert sorted(p.name for p in (killed / "best").iterdir()) == sorted(p.name for p in (straight / "best").iterdir())
    (step_a, want), (step_b, got) = _checkpoint(straight), _checkpoint(killed)
    assert step_a == step_b == len(rows)
    for x, y in zip(jax.tree.leaves(want["params"]), jax.tree.leaves(got["params"]), strict=True):
        np.testing.assert_array_equal(x, y)
    return straight, killed
