"""What each change from the paper's CERiL buys: a ladder of runs from the paper's model
(`model=ceril preset=paper`) to the best recipe (`preset=best`), one change per rung.

    python experiments/ladder.py [envs=cartpole,pendulum] [seeds=0] [out=results/ladder] [train=true]

Each rung applies one change of the recipe on top of every earlier one: normalised
projection targets; the heads read the projection head's estimate; the estimates of
the last decisions stacked; the event-integral channel; the encoder's own learning rate; the epochs; annealed
learning rates; N = 3 sub-steps; the critic on the true state; the event camera's
contrast thresholds; an entropy bonus; then the env's PPO settings instead of the authors' (whatever still
differs, so that the last rung is the recipe itself; a test checks both).
A rung that changes nothing on an env is left out there. Each run trains at the env's
budget into `out/<env>/<k>-<rung>/seed<S>/` (a finished run is kept, a killed one
resumed, as the table does), on tuning seeds only. Prints, per rung, the final and best
greedy returns over the seeds and the env steps to the env's solved threshold (gymnasium's
`reward_threshold`: CartPole 475, MountainCar -110; Pendulum has none), and writes
`out/ladder.md`.
"""

from __future__ import annotations

import json
import sys
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ceril_jax import cli, stats, table
from ceril_jax import config as C
from ceril_jax.cli import show_value

# (name, the config keys the rung takes from the recipe), in the order they are applied.
# Normalised targets come first: the first suspect for the paper's model's gap
# (docs/RESULTS.md), so its rung is that change alone against the paper's model.
CHANGES = (
    ("normalised targets", ("ppo.proj_normalize", "ppo.normalize_targets")),
    ("heads on the projection", ("net.head_input",)),
    ("stacked estimates", ("net.head_stack",)),
    ("integral channel", ("net.integrate",)),
    ("encoder learning rate", ("ppo.encoder_lr",)),
    ("epochs", ("ppo.epochs", "ppo.proj_epochs")),
    ("annealing", ("ppo.anneal_lr",)),
    ("N = 3", ("sim.substeps",)),
    ("critic on the state", ("net.critic_input",)),
    ("event thresholds", ("events.threshold_pos", "events.threshold_neg")),
    ("entropy bonus", ("ppo.ent_coef",)),
)
REST = "the env's PPO settings"  # the last rung: whatever else the recipe sets (`ppo.*` alone: a test checks it)
# gymnasium's reward_threshold of each env (None: it has none).
SOLVED = {"cartpole": 475.0, "pendulum": None, "mountaincar": -110.0}


def _flat(cfg: C.TrainConfig) -> dict:
    """The settings a rung can change (the preset's name is not one: its values are)."""
    return {k: v for k, v in C.compared_settings(C.to_dict(cfg)).items() if k != "preset"}


def rungs(env: str) -> list[tuple[str, tuple[str, ...]]]:
    """(rung name, its trainer words on top of `model=ceril preset=paper`) from the
    paper's model to the recipe: the rungs of `CHANGES` that change something on `env`,
    each with every earlier change, then `REST`."""
    paper, recipe = (_flat(C.parse([f"env={env}", "model=ceril", f"preset={p}"])) for p in ("paper", "best"))
    differ = {k for k in recipe if recipe[k] != paper[k]}
    words: list[str] = []
    ladder = [("the paper's model", ())]
    for name, keys in (*CHANGES, (REST, tuple(sorted(differ - {k for _, ks in CHANGES for k in ks})))):
        changed = [k for k in keys if k in differ]
        if changed:
            words += [f"{k}={show_value(recipe[k])}" for k in changed]
            ladder.append((name, tuple(words)))
    return ladder


@dataclass(frozen=True)
class Options:
    envs: tuple[str, ...] = ("cartpole", "pendulum")
    """envs, comma-separated (cartpole, pendulum, mountaincar)"""
    seeds: tuple[int, ...] = (0,)
    """tuning seeds, comma-separated"""
    out: str = "results/ladder"
    """the ladder's folder"""
    train: bool = True
    """train the missing runs (false: report the finished ones)"""
    table: str = "results"
    """the table's folder (`python -m ceril_jax.table out=`), whose `ceril` runs are the last rung's"""

    def __post_init__(self):
        for env in self.envs:
            cli.check(env in SOLVED, "envs", env, str(list(SOLVED)))
        table.check_tuning_seeds("seeds", self.seeds)


def cells(opts: Options) -> list[tuple[int, str, table.Cell]]:
    """(rung index, rung name, its run) for every env, rung and seed."""
    out = []
    for env in opts.envs:
        steps = C.parse([f"env={env}"]).total_steps
        for k, (name, words) in enumerate(rungs(env)):
            slug = f"{k}-" + "".join(c if c.isalnum() else "_" for c in name).strip("_")
            for seed in opts.seeds:
                if name == REST:  # the recipe: the table's run (its words give `preset=best`, a test checks)
                    out.append((k, name, table.grid([env], ["ceril"], [seed], 1.0, Path(opts.table))[0]))
                    continue
                folder = Path(opts.out) / env / slug / f"seed{seed}"
                argv = (f"env={env}", "model=ceril", "preset=paper", *words, f"seed={seed}", f"out={folder}")
                out.append((k, name, table.Cell(env, "ceril", seed, folder, argv, steps)))
    return out


def summary_row(env: str, name: str, runs: list[table.Cell], stale: dict) -> str:
    done = [c for c in runs if table.status(c, stale) == "done"]
    finals = [json.loads((c.folder / "eval.json").read_text())["mean_return"] for c in done]
    evals = [json.loads((c.folder / "evals.json").read_text()) for c in done]
    bests = [max(e["mean_return"] for e in ev) for ev in evals]
    threshold = SOLVED[env]
    reached = (
        [next((e["env_steps"] for e in ev if e["mean_return"] >= threshold), None) for ev in evals]
        if threshold is not None
        else []
    )
    f = lambda v: f"{v:,.1f}"  # noqa: E731
    if not finals:
        final = best = "not run"
    elif len(finals) == 1:  # one seed: no interval
        final, best = f(finals[0]), f(bests[0])
    else:
        mean, low, high = stats.mean_ci(finals)
        final = f"{f(mean)} [{f(low)}, {f(high)}] ({', '.join(f(v) for v in finals)})"
        best = f(float(np.mean(bests)))
    solved = (
        "-"
        if threshold is None or not finals
        else ", ".join("never" if r is None else f"{r / 1e3:,.0f}k" for r in reached)
    )
    return f"| {env} | {name} | {len(done)} of {len(runs)} | {final} | {best} | {solved} |"


def ladder(opts: Options) -> int:
    todo = cells(opts)
    # A rung's folder trained at other settings (a recipe changed since) is neither
    # counted nor trained over: what it holds is kept.
    stale = table.stale_cells([cell for _, _, cell in todo])
    table.name_stale(stale, "ladder", "its rung")
    failed = []
    if opts.train:
        for _, _, cell in todo:
            state = table.status(cell, stale)
            if state in ("new", "resume", "extend"):
                code, log = table.train(cell, state)
                failed += [log] if code else []
    lines = [
        "| env | rung (every change above it applied) | seeds | final return: mean [95% CI] (per seed) | best evaluation (mean over seeds) | env steps to solved |",
        "|---|---|---|---|---|---|",
    ]
    for env in opts.envs:
        for k, (name, _) in enumerate(rungs(env)):
            lines.append(summary_row(env, name, [c for i, _, c in todo if c.env == env and i == k], stale))
    text = "\n".join(lines) + "\n"
    Path(opts.out).mkdir(parents=True, exist_ok=True)
    (Path(opts.out) / "ladder.md").write_text(text)
    print(text)
    for log in failed:
        print(f"[ladder] failed (log: {log})", file=sys.stderr)
    return 1 if failed else 0


def main(argv: list[str]) -> int:
    return cli.run(ladder, Options, __doc__, argv)


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
