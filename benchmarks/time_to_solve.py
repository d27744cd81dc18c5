"""Time to a solved agent: wall time and env steps until CartPole's greedy evaluation first reaches 475.

    python benchmarks/time_to_solve.py [seeds=0,1,2] [out=results] [train=true|false] [sb3=true|false]
                                       [sb3_seeds=0]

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
"""

from __future__ import annotations

import importlib.util
import json
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ceril_jax import cli, table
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

    def __post_init__(self):
        table.check_tuning_seeds("seeds", self.seeds)


def main(argv: list[str]) -> int:
    return cli.run(benchmark, Options, __doc__, argv)


def benchmark(args: Options) -> None:
    print(machine())
    cells = table.grid(["cartpole"], ["ceril", "state"], args.seeds, 1.0, Path(args.out))
    stale = table.stale_cells(cells)
    for cell in cells:
        state = table.status(cell, stale)
        if args.train and state in ("new", "resume", "extend"):
            table.train(cell, state)
    print(
        f"{'model':<7} {'seed':>4} {'first >= 475: wall':>19} {'from start':>11} {'env steps':>10} {'final':>7} "
        f"{'best':>7} {'run wall':>9} {'first update':>13} {'cached':>7}"
    )
    solve_times = {}
    for cell in cells:
        if cell in stale or not (cell.folder / "eval.json").exists():
            print(
                f"{cell.model:<7} {cell.seed:>4}   {'(settings differ from the preset: skipped)' if cell in stale else '(not finished)'}"
            )
            continue
        evals = json.loads((cell.folder / "evals.json").read_text())
        summary = json.loads((cell.folder / "eval.json").read_text())
        hit = first_solved(evals)
        if hit is not None:
            solve_times.setdefault(cell.model, []).append(hit["wall_s"])
        # From the command's start: the run's clock (wall_s) starts `setup_s` after it
        # (runs that predate its record: "-"); `start_s`, its first update.
        setup, first_update = summary.get("setup_s"), summary.get("start_s")
        since = f"{hit['wall_s'] + setup:>9.0f} s" if hit and setup is not None else f"{'-':>11}"
        when = (
            f"{hit['wall_s']:>17.0f} s {since} {hit['env_steps'] / 1e3:>9.0f}k"
            if hit
            else f"{'never':>19} {since} {'-':>10}"
        )
        cached = "{}/{}".format(*summary["cached_programs"]) if "cached_programs" in summary else "-"
        print(
            f"{cell.model:<7} {cell.seed:>4} {when} {summary['mean_return']:>7.1f} {summary['best_mean_return']:>7.1f} "
            f"{summary['wall_s']:>7.0f} s {f'{first_update:.1f} s' if first_update is not None else '-':>13} {cached:>7}"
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
