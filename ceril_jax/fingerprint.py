"""Whether this checkout's code computes what a run computed: its first update, again.

A run's first metrics row (update 1: its losses, episode statistics and counters) is a
function of its config, its seed, the training code and the CPU it ran on. `first_row`
trains that update again here, at the run's saved config, in the program it ran in (one
run, or the seeds of `seeds=` vmapped together), and `verdict` compares the two rows:
exactly on the CPU the run started on, where a change to the numbers (a constant in a
loss, an initialiser, the order of a sum) shows and one that leaves them alone (docs,
logging, the table's code) does not. On another CPU the same code rounds differently,
so there the rows need only agree to float rounding (`ROUNDING`; a change that only
reorders sums does not show), and where they part further this CPU cannot tell. What
it cannot see: code that only later updates reach (a warm-up's end, evaluations), and a
run resumed on other code than it started on (its eval.json lists each commit).
"""

from __future__ import annotations

import csv
import dataclasses
import json
from pathlib import Path

import numpy as np

from ceril_jax import config as C
from ceril_jax.run_folder import CLOCK


def recorded_row(folder: Path) -> dict[str, float] | None:
    """The run's first metrics row, its clock left out: eval.json's `first_update` (a
    finished run), else metrics.csv's first row (one in flight); None without either."""
    folder = Path(folder)
    summary = folder / "eval.json"
    if summary.exists() and "first_update" in (recorded := json.loads(summary.read_text())):
        return {k: float(v) for k, v in recorded["first_update"].items()}
    path = folder / "metrics.csv"
    if not path.exists():
        return None
    with open(path, newline="") as f:
        row = next(csv.DictReader(f), None)
    return None if row is None else {k: float(v) for k, v in row.items() if k not in CLOCK}


def first_row(folder: Path) -> dict[str, float]:
    """The first metrics row of the run in `folder`, trained again on this code: its
    saved config, its seed (and the other seeds of its program, `program_seeds` in its
    eval.json), one update of the run's own compiled chunk."""
    import jax

    from ceril_jax.ppo.trainer import make_train
    from ceril_jax.run_folder import METRIC_KEYS
    from ceril_jax.train import program

    folder = Path(folder)
    cfg = C.load_saved(folder / "config.yaml")
    summary = folder / "eval.json"
    seeds = (json.loads(summary.read_text()).get("program_seeds") if summary.exists() else None) or [cfg.seed]
    trainer = make_train(dataclasses.replace(cfg, resume="", seeds=()))
    # `until` = 1 sub-step: the chunk's first update runs, the rest are skipped (the
    # run's own program: the same scan length, the same compiled sums).
    train_chunk, _, runner = program(trainer, seeds)
    _, metrics = train_chunk(runner, np.ones(len(seeds), np.int32) if len(seeds) > 1 else np.int32(1))
    if len(seeds) > 1:
        metrics = jax.tree.map(lambda x: x[seeds.index(cfg.seed)], metrics)
    metrics = jax.device_get(metrics)
    row = {k: float(metrics[k][0]) for k in metrics if k in METRIC_KEYS}
    return row | {"update": 1.0, "env_steps": int(metrics["substeps"][0]) / cfg.sim.substeps}


# How far apart the first update's numbers may be where the run started on another CPU
# (relative): XLA compiles for the host's CPU, whose instructions round differently (on
# CartPole `ceril`, 2e-7 to 3e-6 between two x86-64 CPUs; one loss weight 2% off moves the
# loss by 1e-2).
ROUNDING = 1e-4


def started_cpu(folder: Path) -> str | None:
    """The CPU the run's first process trained on (config.yaml's provenance), or None
    where the run does not say (runs before it was recorded)."""
    from omegaconf import OmegaConf

    provenance = OmegaConf.to_container(OmegaConf.load(Path(folder) / "config.yaml")).get("provenance") or [{}]
    return provenance[0].get("cpu")


SAME, OLDER, ANOTHER_CPU = "same", "older code", "another CPU"  # `verdict`'s answers


def verdict(folder: Path) -> str:
    """Whether this code trains the run's first update to its recorded numbers: `SAME`
    (exactly, on the CPU the run started on; to within `ROUNDING` on another, or on one
    it did not record), `OLDER` (they differ on its own CPU, or the run has no record),
    or `ANOTHER_CPU` (they differ beyond rounding, and the run started on another CPU,
    where a long first rollout parts by rounding alone: this CPU cannot tell)."""
    from ceril_jax import provenance

    recorded = recorded_row(folder)
    if recorded is None:
        return OLDER
    again = first_row(folder)
    here = started_cpu(folder) == provenance.cpu()
    if _agree(recorded, again, 0.0 if here else ROUNDING):
        return SAME
    return OLDER if here else ANOTHER_CPU


def _agree(recorded: dict, again: dict, rtol: float) -> bool:
    """The same keys, each value within `rtol` of the recorded one (NaN equal to NaN)."""
    close = lambda a, b: abs(a - b) <= rtol * abs(a) or (np.isnan(a) and np.isnan(b))  # noqa: E731
    return recorded.keys() == again.keys() and all(close(recorded[k], again[k]) for k in recorded)


def same_numbers(folder: Path) -> bool:
    """Whether this code trains the run's first update to its recorded numbers (`verdict`)."""
    return verdict(folder) == SAME
