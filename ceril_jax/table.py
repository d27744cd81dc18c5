"""The paper's Table 1, rebuilt: every env x model x seed at its preset, one command.

    python -m ceril_jax.table [envs=cartpole,pendulum,mountaincar]
                              [models=ceril,naturecnn,naturecnn_e,snn,state,ceril:paper]
                              [seeds=tuning] [budget=1.0] [out=results] [train=true] [vmap_seeds=true]

Each run trains `python -m ceril_jax.train env=E model=M seed=S` at the preset (the same
env-step budget for every model of an env; `budget=` scales it, for a quick look) into
`out/runs/<env>/<model>/seed<S>/`. A row `MODEL:PRESET` trains at that preset instead
of the best recipe: `ceril:paper`, the paper's CERiL (`preset=paper`), a row beside
`ceril` on the pure-JAX envs by default, into `out/runs/<env>/ceril_paper/`. `seeds` takes integers and the named sets `tuning`
(0-2, the seeds the presets were chosen on) and `held-out` (100-104, which no decision
about a preset may look at); `seeds=tuning,held-out` gives a row per set.

A finished run is skipped, a killed one resumed, one finished at a smaller budget
extended (resume with the larger `total_steps`) unless its learning rate was annealed
over the smaller budget (the extension would not follow the larger budget's schedule:
reported, kept as it is), and one whose settings differ from the current preset reported
as stale and left untouched. The fresh seeds of `state` train together, vmapped in one
program (`python -m ceril_jax.train seeds=...`; pure-JAX envs), unless
`vmap_seeds=false`; the convolutional models train seed by seed. `train=false` only
rebuilds the table and plots from the run folders. Pong is opt-in (`envs=pong`).

Writes `out/table.md` and `out/table.csv` (per row: the mean final return with its 95%
bootstrap interval, the sample std, the IQM from 5 seeds, the best of the scheduled
evaluations; `ceril_jax.stats`), `out/<env>.png` and the performance profile
`out/profile.png` (`profile`).
"""

from __future__ import annotations

import csv
import io
import json
import subprocess
import sys
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ceril_jax import cli, plots, provenance, stats
from ceril_jax import config as C
from ceril_jax.registry import MODELS, is_bridged

# The paper's Table 1 (best average reward), per env and model.
PAPER_TABLE = {
    "pendulum": {"naturecnn": -1242.2, "naturecnn_e": -1236.6, "snn": -1177.1, "ceril": -638.7},
    "cartpole": {"naturecnn": 9.4, "naturecnn_e": 137.4, "snn": 87.3, "ceril": 438.8},
    "pong": {"naturecnn": 17.9, "naturecnn_e": 15.04, "snn": -17.2, "ceril": 1.0},
    "mountaincar": {"naturecnn": -200.0, "naturecnn_e": -200.0, "snn": -200.0, "ceril": -97.6},
}
# A row is a model at its best recipe (`preset=best`), or `MODEL:PRESET` for another
# preset: `ceril:paper` is the paper's CERiL (model=ceril preset=paper: the heads on the
# encoder's detached features and the authors' PPO table; docs/RESULTS.md lists what
# else differs from the authors' setup).
PAPER_CERIL = "ceril:paper"
ROWS = C.MODELS + (PAPER_CERIL,)


def row_model(row: str) -> str:
    """The model a row trains (`ceril:paper` -> `ceril`)."""
    return row.split(":", 1)[0]


def default_rows(env: str) -> tuple[str, ...]:
    """Every model, and the paper's CERiL beside it on the pure-JAX envs (Pong's column is
    the paper's models at their recipes)."""
    return C.MODELS if is_bridged(env) else ROWS


LABELS = {
    "ceril": "CERiL (EDeNN, events)",
    PAPER_CERIL: "CERiL, the paper's model and PPO table",
    "naturecnn": "NatureCNN (RGB)",
    "naturecnn_e": "NatureCNN-e (event frames)",
    "snn": "SNN (events)",
    "state": "MLP (true state)",
}
# A random policy's return per env, the 0 of the normalised scores (`profile.png`):
# gymnasium's CartPole-v1, Pendulum-v1 and MountainCar-v0 over 100 seeded episodes of
# uniform actions (tests/test_table.py measures them again); Pong's from the DQN paper
# (Mnih et al., Nature 2015, Extended Data Table 2).
RANDOM_RETURN = {"cartpole": 23.7, "pendulum": -1207.6, "mountaincar": -200.0, "pong": -20.7}
# Named seed sets. No decision about a preset, a default or a recipe may look at a run
# on the held-out seeds: the presets were tuned on seeds 0-2, and the held-out rows say
# how they do on seeds they never saw.
SEED_SETS = {"tuning": (0, 1, 2), "held-out": (100, 101, 102, 103, 104)}


def check_tuning_seeds(key: str, seeds) -> None:
    """A named error for held-out seeds given to a study that may inform a choice
    (the benchmarks' training runs): those seeds are Table 1's alone."""
    held = SEED_SETS["held-out"]
    C._check(not set(held) & set(seeds), key, seeds, f"seeds other than the held-out {list(held)}")


@dataclass(frozen=True)
class Options:
    envs: tuple[str, ...] = ("cartpole", "pendulum", "mountaincar")
    """envs, comma-separated (`pong` and `gym:<id>` are opt-in)"""
    models: tuple[str, ...] = ()
    """rows, comma-separated: models at their best recipe, and `ceril:paper` (the paper's CERiL: model=ceril preset=paper); empty: every model, and `ceril:paper` on the pure-JAX envs"""
    seeds: tuple[str, ...] = ("tuning",)
    """seeds, comma-separated: integers and the named sets `tuning` (0-2) and `held-out` (100-104)"""
    budget: float = 1.0
    """each preset's env-step budget times this (a quick look: 0.05)"""
    out: str = "results"
    """the folder of table.md, table.csv, the plots and runs/"""
    train: bool = True
    """train the missing runs (false: rebuild the table and plots from the run folders)"""
    vmap_seeds: bool = True
    """train the fresh seeds of `state` together, vmapped in one program"""

    def __post_init__(self):
        for env in self.envs:
            C._check_env(env)
        for row in self.models:
            C._check(row in ROWS, "models", row, str(list(ROWS)))
        seeds = self.seed_list
        C._check(bool(seeds) and len(set(seeds)) == len(seeds), "seeds", self.seeds, "each seed once")
        C._check(self.budget > 0, "budget", self.budget, "> 0 (a fraction of each preset's env steps)")

    @property
    def seed_list(self) -> list[int]:
        seeds = []
        for token in map(str, self.seeds):
            if token in SEED_SETS:
                seeds += SEED_SETS[token]
            else:
                C._check(token.lstrip("-").isdigit(), "seeds", token, f"integers or the seed sets {list(SEED_SETS)}")
                seeds.append(int(token))
        return seeds


@dataclass(frozen=True)
class Cell:
    env: str
    model: str  # the row: a model, or `MODEL:PRESET` (`ROWS`)
    seed: int
    folder: Path
    argv: tuple[str, ...]  # the trainer's command line for a fresh run
    total_steps: int

    @property
    def seed_set(self) -> str:
        """The named seed set the seed belongs to ('other' for none)."""
        return next((name for name, seeds in SEED_SETS.items() if self.seed in seeds), "other")


def grid(envs, rows, seeds, budget: float, out: Path) -> list[Cell]:
    """The cells of `rows` (`ROWS`' names; empty: each env's `default_rows`) on `envs`."""
    cells = []
    for env in envs:
        steps = max(1, int(round(C.preset(env, "ceril").get("total_steps", C.TrainConfig.total_steps) * budget)))
        for row in rows or default_rows(env):
            preset = [f"preset={row.split(':', 1)[1]}"] if ":" in row else []
            for seed in seeds:
                folder = out / "runs" / env.replace(":", "_") / row.replace(":", "_") / f"seed{seed}"
                argv = (
                    f"env={env}",
                    f"model={row_model(row)}",
                    *preset,
                    f"seed={seed}",
                    f"total_steps={steps}",
                    f"out={folder}",
                )
                cells.append(Cell(env, row, seed, folder, argv, steps))
    return cells


def _saved_config(folder: Path) -> dict | None:
    from omegaconf import OmegaConf

    path = folder / "config.yaml"
    return OmegaConf.to_container(OmegaConf.load(path)) if path.exists() else None


def differences(cell: Cell, want: dict) -> list[str]:
    """Settings in which the run folder's config differs from `want`, the cell's
    resolved preset (`C.to_dict` of it)."""
    saved = _saved_config(cell.folder)
    if saved is None:
        return []
    have = C.compared_settings(C.to_dict(C.from_dict(saved)))
    return sorted(k for k, v in C.compared_settings(want).items() if have.get(k) != v)


def stale_cells(cells: list[Cell]) -> dict:
    """The cells whose folder holds a run at other settings than the current preset, with
    the settings that differ (every preset is resolved once, before anything runs)."""
    wanted = {cell: C.to_dict(C.parse(list(cell.argv))) for cell in cells}
    return {cell: keys for cell in cells if (keys := differences(cell, wanted[cell]))}


def name_stale(stale: dict, report: str, settings: str) -> None:
    """Print each folder of `stale` (`stale_cells`), whose run trained at other settings
    than `settings`: kept as it is, out of `report` (the table, the ladder)."""
    for cell, keys in stale.items():
        print(
            f"[{report}] {cell.folder}: trained with other settings than {settings} ({', '.join(keys)}); "
            f"left as it is and out of the {report}: move it away to rerun it",
            flush=True,
        )


def status(cell: Cell, stale: dict) -> str:
    """'done', 'stale', 'extend', 'short' (finished at a smaller budget, annealed over it),
    'resume' or 'new' (`stale`: the cells whose folder holds a run at other settings)."""
    saved = _saved_config(cell.folder)
    if saved is None:
        return "new"
    if cell in stale:
        return "stale"
    summary = cell.folder / "eval.json"
    if summary.exists() and json.loads(summary.read_text()).get("status") == "finished":
        if saved["total_steps"] >= cell.total_steps:
            return "done"
        return "short" if C.from_dict(saved).ppo.anneal_lr else "extend"
    return "resume"


def train_together(cells: list[Cell]) -> tuple[int, Path]:
    """Fresh runs of one env and model, their seeds vmapped in one program (`seeds=`)."""
    first = cells[0]
    seeds = ",".join(str(c.seed) for c in cells)
    argv = [a for a in first.argv if not a.startswith(("seed=", "out="))]
    argv += [f"seeds={seeds}", f"out={first.folder.parent}"]
    log = first.folder.parent / f"seeds{seeds.replace(',', '_')}.log"
    return _launch(f"{first.env} / {first.model} / seeds {seeds}: new", argv, log), log


def train(cell: Cell, state: str) -> tuple[int, Path]:
    """One run: fresh, or a killed one resumed, or a finished one extended to the budget."""
    if state == "new":
        argv = list(cell.argv)
    else:
        argv = [
            f"resume={cell.folder}",
            f"total_steps={max(cell.total_steps, _saved_config(cell.folder)['total_steps'])}",
        ]
    log = cell.folder.parent / f"seed{cell.seed}.log"
    return _launch(f"{cell.env} / {cell.model} / seed {cell.seed}: {state}", argv, log), log


def _launch(what: str, argv: list[str], log: Path) -> int:
    """`python -m ceril_jax.train ARGV`, announced, its output appended to `log`."""
    print(f"[table] {what}: python -m ceril_jax.train {' '.join(argv)}", flush=True)
    log.parent.mkdir(parents=True, exist_ok=True)
    with open(log, "a") as out:
        return subprocess.run(
            [sys.executable, "-m", "ceril_jax.train", *argv], stdout=out, stderr=subprocess.STDOUT
        ).returncode


def scheduled_best(evals: list[dict], total_steps: int, points: int = C.TrainConfig.eval_points) -> tuple[float, int]:
    """(best mean return, how many evaluations it is the best of) over a run's
    evaluations at the `eval_points` schedule: for each point k / points of the budget,
    the first evaluation at or past it. A run trained on that schedule has exactly one
    there (`points` of them); a run evaluated more often is read at the same points, so
    that `best` is the maximum of the same count in every env; one evaluated less often
    has fewer."""
    chosen = []
    for k in range(1, points + 1):
        at = next((e for e in evals if e["env_steps"] >= k * total_steps / points), None)
        if at is not None and at not in chosen:
            chosen.append(at)
    chosen = chosen or evals[-1:]
    return max(e["mean_return"] for e in chosen), len(chosen)


def env_eval_points(env: str) -> int:
    """The evaluation schedule of an env's preset (the same for every model)."""
    return C.parse([f"env={env}"]).eval_points


def _run_result(cell: Cell) -> dict | None:
    """A finished run's eval.json, with its best over the scheduled evaluations."""
    path = cell.folder / "eval.json"
    summary = json.loads(path.read_text()) if path.exists() else {}
    if summary.get("status") != "finished":
        return None
    evals_path = cell.folder / "evals.json"
    evals = json.loads(evals_path.read_text()) if evals_path.exists() else []
    total = _saved_config(cell.folder)["total_steps"] if (cell.folder / "config.yaml").exists() else cell.total_steps
    points = env_eval_points(cell.env)
    best, count = scheduled_best(evals, total, points) if evals else (summary["best_mean_return"], 0)
    return summary | {"scheduled_best": best, "scheduled_evaluations": count, "budget": cell.total_steps}


def in_flight(cell: Cell) -> float | None:
    """The env steps an unfinished run has reached (its last metrics row), or None
    where the cell has no run or a finished one."""
    summary = cell.folder / "eval.json"
    if summary.exists() and json.loads(summary.read_text()).get("status") == "finished":
        return None
    metrics = cell.folder / "metrics.csv"
    if not metrics.exists():
        return None
    with open(metrics) as f:
        rows = list(csv.DictReader(f))
    return float(rows[-1]["env_steps"]) if rows else 0.0


def collect(cells: list[Cell], stale: dict, verdicts: dict | None = None) -> list[dict]:
    """One row per (env, model, seed set): the finished seeds' results at the current
    preset, with the aggregates of `ceril_jax.stats`, and how many of them this code
    would not compute or cannot check on this CPU (`verdicts`: `code_verdicts`; a run
    without one counts as older code). A seed set other than the first one asked for
    gets a row only where some of its seeds have a run folder."""
    from ceril_jax import fingerprint

    verdicts = verdicts or {}
    rows = []
    sets = list(dict.fromkeys(c.seed_set for c in cells))
    for env in dict.fromkeys(c.env for c in cells):
        for model in dict.fromkeys(c.model for c in cells if c.env == env):
            for seed_set in sets:
                mine = [c for c in cells if (c.env, c.model, c.seed_set) == (env, model, seed_set)]
                if not mine or (seed_set != sets[0] and not any(c.folder.exists() for c in mine)):
                    continue
                results = [
                    r | {"verdict": verdicts.get(c.folder, fingerprint.OLDER)}
                    for c in mine
                    if c not in stale and (r := _run_result(c)) is not None
                ]
                rows.append(_row(env, model, seed_set, mine, results))
    return rows


def _row(env: str, model: str, seed_set: str, cells: list[Cell], results: list[dict]) -> dict:
    from ceril_jax import fingerprint

    final = np.array([r["mean_return"] for r in results])
    none = dict.fromkeys(("final_mean", "ci_low", "ci_high", "final_std", "iqm", "best_mean", "env_steps", "wall_s"))
    numbers = none
    if results:
        mean, low, high = stats.mean_ci(final)
        numbers = dict(
            final_mean=mean,
            ci_low=low,
            ci_high=high,
            final_std=stats.sample_std(final),
            iqm=stats.iqm(final) if final.size >= 5 else None,
            best_mean=float(np.mean([r["scheduled_best"] for r in results])),
            env_steps=float(np.mean([r["env_steps"] for r in results])),
            wall_s=float(np.mean([r["wall_s"] for r in results])),
        )
    return dict(
        env=env,
        model=model,
        seed_set=seed_set,
        seed_list=seed_ranges(c.seed for c in cells),
        seeds=len(results),
        of=len(cells),
        **numbers,
        # the fewest evaluations a run's best is taken over (fewer than eval_points:
        # a run evaluated less often than the schedule)
        best_of=min((r["scheduled_evaluations"] for r in results), default=None),
        # seeds trained in one program each report the program's wall time
        program_seeds=max((len(r.get("program_seeds", [])) for r in results), default=0),
        paper=PAPER_TABLE.get(env, {}).get(row_model(model)),
        older_code=sum(r["verdict"] == fingerprint.OLDER for r in results),
        # runs started on another CPU whose first update parts beyond rounding here
        other_cpu=sum(r["verdict"] == fingerprint.ANOTHER_CPU for r in results),
        # finished runs that stopped short of the table's budget (a `budget=` below 1)
        short=sum(r["env_steps"] < r["budget"] for r in results),
        in_flight=", ".join(f"{v / 1e3:,.0f}k" for c in cells if (v := in_flight(c)) is not None),
        points=env_eval_points(env),
        finals=",".join(f"{v:.2f}" for v in final),
    )


def seed_ranges(seeds) -> str:
    """Seeds as runs of consecutive integers: 0-2,5,100-104."""
    parts, seeds = [], sorted(seeds)
    for seed in seeds:
        if parts and seed == parts[-1][1] + 1:
            parts[-1][1] = seed
        else:
            parts.append([seed, seed])
    return ",".join(f"{a}-{b}" if b > a + 1 else f"{a},{b}" if b > a else f"{a}" for a, b in parts)


# out/FINGERPRINTS: which runs this training code computes, per digest of the code.
FINGERPRINTS = "fingerprints.json"


def code_verdicts(cells: list[Cell], stale: dict, out: Path) -> dict[Path, str]:
    """Whether this checkout's code computes each run's numbers (`fingerprint.verdict`,
    by run folder): its first update trained again and compared with its record, one
    run per group of a row's runs that started on the same commit, unmodified, and CPU
    (they share its config but the seed: the same program; a run started on modified
    files is its own group). The verdicts are kept in out/fingerprints.json
    under the training code's digest, so that a rebuild trains nothing until the code
    changes; each as it comes, so that a rebuild stopped part way keeps the ones it
    reached. A run with no record of its first update has no verdict (older code)."""
    from ceril_jax import fingerprint
    from ceril_jax.run_folder import atomic_write

    path, digest = out / FINGERPRINTS, provenance.training_code_digest()
    kept = json.loads(path.read_text()).get(digest, {}) if path.exists() else {}
    groups: dict[tuple, list[Cell]] = {}
    recorded = {}
    for cell in cells:
        if cell in stale or (saved := _saved_config(cell.folder)) is None:
            continue
        recorded[cell] = fingerprint.recorded_row(cell.folder)
        if recorded[cell] is None:
            continue
        started = (saved.get("provenance") or [{}])[0]
        # a run started on modified files shares its code with no other run for certain
        same_code = json.dumps(started, sort_keys=True) if started.get("dirty") is False else str(cell.folder)
        groups.setdefault((cell.env, cell.model, same_code), []).append(cell)
    by_folder = {}
    for members in groups.values():
        probe = min(members, key=lambda c: c.seed)
        name = f"{probe.folder.relative_to(out).as_posix()} {json.dumps(recorded[probe], sort_keys=True)}"
        if name not in kept:
            print(f"[table] {probe.folder}: its first update trained again on this code", flush=True)
            kept[name] = fingerprint.verdict(probe.folder)
            out.mkdir(parents=True, exist_ok=True)  # the other envs' and rows' verdicts kept too
            atomic_write(path, json.dumps({digest: kept}, indent=1, sort_keys=True) + "\n")
        verdict = kept[name]
        if isinstance(verdict, bool):  # kept before verdicts had three answers
            verdict = fingerprint.SAME if verdict else fingerprint.OLDER
        by_folder.update((c.folder, verdict) for c in members)
    return by_folder


def markdown(rows: list[dict]) -> str:
    f = lambda v, d=1: "-" if v is None else f"{v:,.{d}f}"  # noqa: E731
    lines = [
        "| env | model | seeds | final return: mean [95% CI] | std | IQM | best evaluation "
        "| env steps | wall per run | paper (Table 1) |",
        "|---|---|---|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        seeds = f"{r['seed_set']} {r['seed_list']}"
        if r["seeds"] != r["of"]:
            seeds += f", {r['seeds']} finished"
        if r.get("short"):
            seeds += f"; {r['short']} short of the budget"
        if r.get("in_flight"):
            seeds += f"; in flight at {r['in_flight']}"
        if r["older_code"]:
            seeds += f"; {r['older_code']} by older code"
        if r.get("other_cpu"):
            seeds += f"; {r['other_cpu']} not checked on this CPU"
        if r["final_mean"] is None:
            final = "not run"
        else:
            final = f"{f(r['final_mean'])} [{f(r['ci_low'])}, {f(r['ci_high'])}]"
        best = f(r["best_mean"])
        if r["best_of"] is not None and r["best_of"] < r.get("points", C.TrainConfig.eval_points):
            best += f" (of {r['best_of']})"
        wall = "-" if r["wall_s"] is None else f"{r['wall_s'] / 60:.1f} min"
        if r["program_seeds"] > 1:
            wall += f" ({r['program_seeds']} seeds in one program)"
        steps = plots.format_steps(r["env_steps"]) if r["env_steps"] else "-"
        lines.append(
            f"| {r['env']} | {r['model']} | {seeds} | {final} | {f(r['final_std'])} | {f(r['iqm'])} | {best} "
            f"| {steps} | {wall} | {f(r['paper'])} |"
        )
    lines += [
        "",
        "Final return: the greedy policy at the end of the budget, each seed's mean over its evaluation "
        "episodes; the mean over seeds with its 95% percentile bootstrap interval (rliable's); std: the "
        "sample std over seeds; IQM: the interquartile mean, with 5 seeds or more. Best evaluation: the "
        "best of the scheduled evaluations at 1/P, 2/P, ... of the budget (P = "
        + ", ".join(f"{env}: {p}" for env, p in dict.fromkeys((r["env"], r.get("points")) for r in rows))
        + "), the mean over seeds ('of n': runs evaluated less often, read at fewer points). Held-out seeds "
        f"{'-'.join(str(s) for s in SEED_SETS['held-out'][::4])}: no preset was chosen on them.",
    ]
    if any(r["older_code"] or r.get("other_cpu") for r in rows):
        lines += [
            "",
            "n by older code: this checkout's code does not train n of the row's runs to their numbers: "
            "the first update of one run per group that started on the same code and CPU, trained again "
            "on the CPU the run started on, differs from its record, or the run has no record of it. "
            "n not checked on this CPU: the runs started on another CPU, which rounds the same code "
            "differently, and their first update, trained again here, differs beyond float rounding "
            "(a long first rollout parts by rounding alone), so this CPU cannot tell "
            "(ceril_jax/fingerprint.py; out/fingerprints.json keeps the verdicts).",
        ]
    return "\n".join(lines) + "\n"


# The paper's statements about Pong (Walters & Hadfield, section "Results"): at 0.6M
# steps CERiL is ahead of every other approach; NatureCNN overtakes it at about 1M.
MILESTONES = {"pong": (600_000, 1_000_000)}


def milestone_rows(cells: list[Cell], stale: dict, env: str) -> list[dict]:
    """Per model: the greedy return of its runs (finished or in flight) at each of the
    env's milestones (the first evaluation at or past it), the mean over runs with its
    95% bootstrap interval."""
    rows = []
    for model in dict.fromkeys(c.model for c in cells if c.env == env):
        row = {"model": model}
        for at in MILESTONES[env]:
            returns = []
            for c in cells:
                path = c.folder / "evals.json"
                if (c.env, c.model) == (env, model) and c not in stale and path.exists():
                    hit = next((e for e in json.loads(path.read_text()) if e["env_steps"] >= at), None)
                    if hit is not None:
                        returns.append(hit["mean_return"])
            row[at] = (*stats.mean_ci(returns), len(returns)) if returns else None
        rows.append(row)
    return rows


def milestone_markdown(env: str, rows: list[dict]) -> str:
    """The milestone table and what it says of the paper's two statements."""
    f = lambda m: "-" if m is None else f"{m[0]:.1f} [{m[1]:.1f}, {m[2]:.1f}] ({m[3]} run{'s' * (m[3] != 1)})"  # noqa: E731
    first, second = MILESTONES[env]
    lines = [
        f"{env} at {first / 1e6:g}M and {second / 1e6:g}M decisions (greedy return, mean over runs [95% CI]):",
        "",
        f"| model | {first / 1e6:g}M | {second / 1e6:g}M |",
        "|---|---|---|",
    ]
    lines += [f"| {r['model']} | {f(r[first])} | {f(r[second])} |" for r in rows]
    by = {r["model"]: r for r in rows}
    ceril = by.get("ceril", {}).get(first)
    others = {m: r[first] for m, r in by.items() if m not in ("ceril", "state") and r[first] is not None}
    lines.append("")
    if ceril is None or not others:
        lines.append(f"Is CERiL ahead of every other approach at {first / 1e6:g}M? Not answered yet: too few runs.")
    else:
        best = max(others, key=lambda m: others[m][0])
        ahead = ceril[0] > others[best][0]
        missing = [m for m, r in by.items() if m not in ("ceril", "state", *others)]
        unrun = f" ({', '.join(missing)}: no run there yet)" if missing else ""
        ram = by.get("state", {}).get(first)
        # The RAM MLP reads the emulator's memory: not one of the paper's approaches.
        beside = f"; the MLP on the RAM (state), not one of the paper's approaches: {ram[0]:.1f}" if ram else ""
        lines.append(
            f"Is CERiL ahead of every other approach at {first / 1e6:g}M? {'Yes' if ahead else 'No'}"
            f"{' of those with runs' if missing else ''}: {ceril[0]:.1f} against {others[best][0]:.1f} for "
            f"{best}, the best of the others{unrun}{beside}."
        )
    nature, ceril = by.get("naturecnn", {}).get(second), by.get("ceril", {}).get(second)
    if nature is None or ceril is None:
        lines.append(f"Has NatureCNN passed CERiL by {second / 1e6:g}M? Not answered yet: too few runs.")
    else:
        passed = nature[0] > ceril[0]
        lines.append(
            f"Has NatureCNN passed CERiL by {second / 1e6:g}M? {'Yes' if passed else 'No'}: "
            f"{nature[0]:.1f} against {ceril[0]:.1f}."
        )
    return "\n".join(lines) + "\n"


def csv_text(rows: list[dict]) -> str:
    buf = io.StringIO()
    writer = csv.DictWriter(buf, fieldnames=list(rows[0]) if rows else ["env"])
    writer.writeheader()
    writer.writerows(rows)
    return buf.getvalue()


def plot(env: str, cells: list[Cell], stale: dict, path: Path) -> None:
    """Evaluation return against env steps, a colour per model and seed set: the mean
    over its current seeds with their min-max band, and the paper's value dashed."""
    curves = []
    sets = list(dict.fromkeys(c.seed_set for c in cells))
    for model in dict.fromkeys(c.model for c in cells if c.env == env):
        for seed_set in sets:
            runs = []
            for c in cells:
                if (c.env, c.model, c.seed_set) == (env, model, seed_set) and (c.folder / "evals.json").exists():
                    if c not in stale:
                        evals = json.loads((c.folder / "evals.json").read_text())
                        runs.append(([e["env_steps"] for e in evals], [e["mean_return"] for e in evals]))
            if not runs and seed_set != sets[0]:
                continue
            n = min((len(x) for x, _ in runs), default=0)
            named = f", {seed_set} seeds" if len(sets) > 1 else ""
            curves.append({
                "x": np.mean([x[:n] for x, _ in runs], axis=0) if runs else None,
                "y": np.stack([y[:n] for _, y in runs]) if runs else None,
                "label": f"{LABELS[model]}{named} ({len(runs)})" if runs else LABELS[model],
                "reference": PAPER_TABLE.get(env, {}).get(row_model(model)) if seed_set == sets[0] else None,
            })  # fmt: skip
    plots.curves_figure(path, env, curves, env=env)


PROFILE_THRESHOLDS = np.linspace(0.0, 2.0, 201)


def profile(rows: list[dict], path: Path) -> bool:
    """rliable's performance profile of each (model, seed set) over the envs where every
    one of its seeds finished: the fraction of runs whose final return, normalised
    between a random policy (0) and the paper's best entry for the env (1), exceeds
    each threshold. Written where some model has every env of the table; whether it
    was."""
    envs = list(dict.fromkeys(r["env"] for r in rows))
    curves = []
    for model in dict.fromkeys(r["model"] for r in rows):
        for seed_set in dict.fromkeys(r["seed_set"] for r in rows):
            mine = [r for r in rows if (r["model"], r["seed_set"]) == (model, seed_set)]
            if len(mine) != len(envs) or any(not r["seeds"] or r["seeds"] != r["of"] for r in mine):
                continue
            scores = np.stack([
                stats.normalized([float(v) for v in r["finals"].split(",")], RANDOM_RETURN[r["env"]],
                                 max(PAPER_TABLE[r["env"]].values()))
                for r in mine
            ], axis=1)  # fmt: skip
            label = f"{LABELS[model]}, {seed_set} seeds ({scores.shape[0]} x {len(envs)} envs)"
            curves.append((label, stats.score_distribution(scores, PROFILE_THRESHOLDS)))
    if not curves:
        return False
    plots.profile_figure(path, PROFILE_THRESHOLDS, curves, envs)
    return True


def main(argv: list[str]) -> int:
    return cli.run(build, Options, __doc__, argv)


def build(opts: Options) -> int:
    """Train what is missing, then write the table, its CSV and the plots."""
    try:
        cells = grid(opts.envs, opts.models, opts.seed_list, opts.budget, Path(opts.out))
        stale = stale_cells(cells)
    except ValueError as e:
        raise cli.UsageError(e) from None
    states = {cell: status(cell, stale) for cell in cells}
    name_stale(stale, "table", "the current preset")
    for cell in cells:
        if states[cell] == "short":
            print(
                f"[table] {cell.folder}: finished at total_steps={_saved_config(cell.folder)['total_steps']} with "
                "the learning rate annealed over it; extending it would not follow the larger budget's schedule: "
                "kept as it is (move it away to rerun it)",
                flush=True,
            )
    failed = []  # (cells, their log)
    for env, model in dict.fromkeys((c.env, c.model) for c in cells) if opts.train else ():
        todo = [c for c in cells if (c.env, c.model) == (env, model) and states[c] in ("new", "resume", "extend")]
        fresh = [c for c in todo if states[c] == "new"]
        # Seeds vmapped in one program pay for small programs (the MLP on the state: 1.18x
        # here) and cost for convolutions, whose per-seed kernels XLA's CPU backend runs
        # as grouped convolutions (docs/BENCHMARKS.md).
        together = MODELS[row_model(model)].encoder is None and not is_bridged(env)
        groups = []
        if opts.vmap_seeds and together and len(fresh) > 1:
            groups.append((fresh, train_together(fresh)))
            todo = [c for c in todo if c not in fresh]
        groups += [([cell], train(cell, states[cell])) for cell in todo]
        failed += [(group, log) for group, (code, log) in groups if code != 0]
    from ceril_jax.run_folder import atomic_write

    out = Path(opts.out)
    out.mkdir(parents=True, exist_ok=True)
    rows = collect(cells, stale, code_verdicts(cells, stale, out))
    text = markdown(rows)
    for env in (e for e in dict.fromkeys(c.env for c in cells) if e in MILESTONES):
        text += "\n" + milestone_markdown(env, milestone_rows(cells, stale, env))
    atomic_write(out / "table.md", text)
    atomic_write(out / "table.csv", csv_text(rows))
    for env in opts.envs:
        plot(env, cells, stale, out / f"{env.replace(':', '_')}.png")
    profile(rows, out / "profile.png")
    print(text)
    for group, log in failed:
        print(f"[table] failed: {', '.join(str(c.folder) for c in group)} (log: {log})", file=sys.stderr)
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
