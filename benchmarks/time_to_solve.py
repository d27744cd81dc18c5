"""Time to a solved agent: wall time and env steps until CartPole's greedy evaluation first reaches 475.

    python benchmarks/time_to_solve.py [seeds=0,1,2] [out=results] [train=true|false] [sb3=true|false]
                                       [sb3_seeds=0] [starts=false]

Trains `model=ceril` and `model=state` on CartPole at the preset for each seed, through
the table's run folders (`python -m ceril_jax.table`: a finished run at the current
preset is reused, not retrained), and prints for each run the wall time and env steps
of the first evaluation at or above 475 (on the run's clock, and from the command's
start: its imports, setup and compilation included), beside its final and best
evaluation, when its first update started and how many of its compiled programs came
from the compilation cache (a second run of a program loads them: `cache=true`). When
stable-baselines3 is installed (`pip install ".[bench]"`), SB3's PPO with NatureCNN on
gymnasium-rendered event frames (`train_throughput.GymEventFrames`) trains for the same
wall time as the median ceril run took to solve, and its best evaluation by then is
printed beside it.

With `starts=true`, each seed's `ceril` run is also trained twice more, as a user's first
and second command would be: into an empty compilation cache of its own (cold), then
again into a new folder with the programs the first left there (warm), both as
`python -m ceril_jax.train env=cartpole seed=S` (the README's main command, its default
preset), under `out/time_to_solve_starts/<cold|warm>/seed<S>/`; their times count from
each command's start. A finished pair is reused; an unfinished one is trained again; a
pair trained at other settings than the command's (a preset changed since) is named and
left as it is: move it away to train the pair again.
"""

from __future__ import annotations

import importlib.util
import json
import shutil
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ceril_jax import cli, table
from ceril_jax import config as C
from ceril_jax.timing import machine

SOLVED = 475.0


def first_solved(evals: list[dict]) -> dict | None:
    return next((e for e in evals if e["mean_return"] >= SOLVED), None)


def sb3_best_within(seconds: float, seed: int, episodes: int = 10) -> tuple[float, float]:
    """SB3 PPO + NatureCNN on event frames at the CartPole preset's PPO settings and the
    ceril preset's sub-steps, trained for `seconds` of wall time (its evaluations
    included, as the ceril runs' are) with a greedy evaluation after every update: (best
    evaluation, env steps trained)."""
    from stable_baselines3.common.env_util import make_vec_env
    from stable_baselines3.common.evaluation import evaluate_policy
    from train_throughput import GymEventFrames, sb3_config, sb3_ppo

    from ceril_jax import config as C

    cfg = sb3_config(C.parse(["env=cartpole", "model=ceril"]), f"seed={seed}")
    p = cfg.ppo
    model, _ = sb3_ppo(cfg)  # the same SB3 setup train_throughput.py times
    eval_env = make_vec_env(GymEventFrames, n_envs=1, seed=seed + 1000, env_kwargs=dict(cfg=cfg))
    best, start = -np.inf, time.perf_counter()
    while time.perf_counter() - start < seconds:
        model.learn(p.num_envs * p.num_steps, reset_num_timesteps=False)
        mean, _ = evaluate_policy(model, eval_env, n_eval_episodes=episodes, deterministic=True)
        best = max(best, float(mean))
    return best, float(model.num_timesteps)


RESULTS = Path(__file__).resolve().parent.parent / "results"  # the repository's, wherever this runs from


@dataclass(frozen=True)
class Options:
    seeds: tuple[int, ...] = (0, 1, 2)
    """the training seeds, comma-separated (tuning seeds only)"""
    out: str = str(RESULTS)
    """the table's folder (run folders under out/runs/)"""
    sb3: bool = True
    """train stable-baselines3 beside, when it is installed"""
    sb3_seeds: tuple[int, ...] | None = None
    """the seeds SB3 trains, each for the budget (null: `seeds`)"""
    train: bool = True
    """train the missing runs (false: report the finished runs only)"""
    starts: bool = False
    """also train each seed's `ceril` run from a cold and then a warm compilation cache (`out/time_to_solve_starts/`)"""

    def __post_init__(self):
        table.check_tuning_seeds("seeds", self.seeds)


def main(argv: list[str]) -> int:
    return cli.run(benchmark, Options, __doc__, argv)


STARTS = ("cold", "warm")


def start_cells(out: Path, seed: int) -> list[table.Cell]:
    """One seed's cold- and warm-cache runs of the README's main command, in `STARTS` order."""
    argv = ("env=cartpole", f"seed={seed}")
    steps = C.parse(list(argv)).total_steps
    return [
        table.Cell("cartpole", "ceril", seed, out / "time_to_solve_starts" / start / f"seed{seed}", argv, steps)
        for start in STARTS
    ]


def cold_and_warm(out: Path, seed: int, train: bool) -> dict[str, Path]:
    """The folders of one seed's cold- and warm-cache runs of the README's main command,
    trained (both, the cold one first, into a cache of their own) unless both finished;
    none where a folder holds a run at other settings than the command's (a preset
    changed since): it is named and kept, as the table keeps its stale runs."""
    cells = start_cells(out, seed)
    stale = table.stale_cells(cells)
    if stale:
        table.name_stale(stale, "time_to_solve", "the README's main command")
        return {}
    folders = {start: cell.folder for start, cell in zip(STARTS, cells)}
    if not train or all((f / "eval.json").exists() for f in folders.values()):
        return folders
    cache = Path(tempfile.mkdtemp(prefix="ceril_jax_cache_"))
    try:
        for start, folder in folders.items():
            shutil.rmtree(folder, ignore_errors=True)  # a pair is only cold then warm together
            folder.parent.mkdir(parents=True, exist_ok=True)
            argv = ["env=cartpole", f"seed={seed}", f"cache_dir={cache}", f"out={folder}"]
            print(f"[time_to_solve] {start}: python -m ceril_jax.train {' '.join(argv)}", flush=True)
            with open(folder.parent / f"seed{seed}.log", "w") as log:
                command = [sys.executable, "-m", "ceril_jax.train", *argv]
                subprocess.run(command, stdout=log, stderr=subprocess.STDOUT, check=True)
    finally:
        shutil.rmtree(cache, ignore_errors=True)
    return folders


def report_row(label: str, seed: int, folder: Path) -> tuple[str, float | None, float | None]:
    """One printed row (the run's first evaluation at or above 475 on its clock and from
    the command's start, env steps to it, final, best, run wall, first update, cached),
    and the two times to 475 (None: never, or a run that predates `setup_s`)."""
    evals = json.loads((folder / "evals.json").read_text())
    summary = json.loads((folder / "eval.json").read_text())
    hit = first_solved(evals)
    # From the command's start: the run's clock (wall_s) starts `setup_s` after it;
    # `start_s`, its first update.
    setup, first_update = summary.get("setup_s"), summary.get("start_s")
    clock = hit["wall_s"] if hit else None
    from_start = clock + setup if hit and setup is not None else None
    since = f"{from_start:>9.0f} s" if from_start is not None else f"{'-':>11}"
    when = f"{clock:>17.0f} s {since} {hit['env_steps'] / 1e3:>9.0f}k" if hit else f"{'never':>19} {since} {'-':>10}"
    cached = "{}/{}".format(*summary["cached_programs"]) if "cached_programs" in summary else "-"
    line = (
        f"{label:<12} {seed:>4} {when} {summary['mean_return']:>7.1f} {summary['best_mean_return']:>7.1f} "
        f"{summary['wall_s']:>7.0f} s {f'{first_update:.1f} s' if first_update is not None else '-':>13} {cached:>7}"
    )
    return line, clock, from_start


def benchmark(args: Options) -> None:
    print(machine())
    cells = table.grid(["cartpole"], ["ceril", "state"], args.seeds, 1.0, Path(args.out))
    stale = table.stale_cells(cells)
    for cell in cells:
        state = table.status(cell, stale)
        if args.train and state in ("new", "resume", "extend"):
            table.train(cell, state)
    starts = {seed: cold_and_warm(Path(args.out), seed, args.train) for seed in args.seeds} if args.starts else {}
    print(
        f"{'model':<12} {'seed':>4} {'first >= 475: wall':>19} {'from start':>11} {'env steps':>10} {'final':>7} "
        f"{'best':>7} {'run wall':>9} {'first update':>13} {'cached':>7}"
    )
    solve_times: dict[str, list[float]] = {}  # the run's clock to 475, per row label
    from_start: dict[str, list[float]] = {}  # from the command's start
    rows = []
    for cell in cells:
        if cell in stale or not (cell.folder / "eval.json").exists():
            why = "(settings differ from the preset: skipped)" if cell in stale else "(not finished)"
            print(f"{cell.model:<12} {cell.seed:>4}   {why}")
        else:
            rows.append((cell.model, cell.seed, cell.folder))
    rows += [
        (f"ceril {start}", seed, f)
        for seed, fs in starts.items()
        for start, f in fs.items()
        if (f / "eval.json").exists()
    ]
    for label, seed, folder in rows:
        line, clock, since = report_row(label, seed, folder)
        print(line)
        for times, t in ((solve_times, clock), (from_start, since)):
            if t is not None:
                times.setdefault(label, []).append(t)
    for start in STARTS:
        if f"ceril {start}" in from_start:
            times = from_start[f"ceril {start}"]
            print(
                f"ceril {start}: median from the command's start to 475 {np.median(times):.0f} s over {len(times)} seeds"
            )
    if not args.sb3:
        print("stable-baselines3: skipped (sb3=false)")
        return
    if importlib.util.find_spec("stable_baselines3") is None:
        print("stable-baselines3: not installed (pip install '.[bench]'), skipped")
        return
    budget = float(np.median(solve_times.get("ceril", [0.0]))) or 600.0
    for seed in args.sb3_seeds if args.sb3_seeds is not None else args.seeds:
        best, steps = sb3_best_within(budget, seed)
        print(
            f"sb3 PPO + NatureCNN (event frames), seed {seed}: best evaluation {best:.1f} within {budget:.0f} s ({steps / 1e3:.0f}k env steps)"
        )


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
