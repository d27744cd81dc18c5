"""The paper's Table 1, rebuilt: every env x model x seed at its preset, one command.

    python -m ceril_jax.table [envs=cartpole,pendulum,mountaincar] [models=ceril,naturecnn,naturecnn_e,snn,state]
                              [seeds=0,1,2] [budget=1.0] [out=results] [train=true] [vmap_seeds=true]

Each run trains `python -m ceril_jax.train env=E model=M seed=S` at the preset (the same
env-step budget for every model of an env; `budget=` scales it, for a quick look) into
`out/runs/<env>/<model>/seed<S>/`. A finished run is skipped, a killed one resumed, one
finished at a smaller budget extended (resume with the larger `total_steps`) unless its
learning rate was annealed over the smaller budget (the extension would not follow the
larger budget's schedule: reported, kept as it is), and one whose settings differ from
the current preset reported as stale and left untouched. The fresh seeds of `state`
train together, vmapped in one program (`python -m ceril_jax.train seeds=...`; pure-JAX
envs), unless `vmap_seeds=false`; the convolutional models train seed by seed.
`train=false` only rebuilds the table and plots from the run folders. Pong is opt-in
(`envs=pong`). Writes `out/table.md`, `out/table.csv` and `out/<env>.png`.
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

from ceril_jax import config as C
from ceril_jax import plots
from ceril_jax.nets.registry import MODELS
from ceril_jax.provenance import code_version
from ceril_jax.sim import is_bridged

# The paper's Table 1 (best average reward), per env and model.
PAPER_TABLE = {
    "pendulum": {"naturecnn": -1242.2, "naturecnn_e": -1236.6, "snn": -1177.1, "ceril": -638.7},
    "cartpole": {"naturecnn": 9.4, "naturecnn_e": 137.4, "snn": 87.3, "ceril": 438.8},
    "pong": {"naturecnn": 17.9, "naturecnn_e": 15.04, "snn": -17.2, "ceril": 1.0},
    "mountaincar": {"naturecnn": -200.0, "naturecnn_e": -200.0, "snn": -200.0, "ceril": -97.6},
}
LABELS = {
    "ceril": "CERiL (EDeNN, events)",
    "naturecnn": "NatureCNN (RGB)",
    "naturecnn_e": "NatureCNN-e (event frames)",
    "snn": "SNN (events)",
    "state": "MLP (true state)",
}
DEFAULTS = {
    "envs": "cartpole,pendulum,mountaincar",
    "models": ",".join(C.MODELS),
    "seeds": "0,1,2",
    "budget": 1.0,
    "out": "results",
    "train": True,
    "vmap_seeds": True,
}


@dataclass(frozen=True)
class Cell:
    env: str
    model: str
    seed: int
    folder: Path
    argv: tuple[str, ...]  # the trainer's command line for a fresh run
    total_steps: int


def grid(envs, models, seeds, budget: float, out: Path) -> list[Cell]:
    cells = []
    for env in envs:
        steps = max(1, int(round(C.preset(env, "ceril").get("total_steps", C.TrainConfig.total_steps) * budget)))
        for model in models:
            for seed in seeds:
                folder = out / "runs" / env.replace(":", "_") / model / f"seed{seed}"
                argv = (f"env={env}", f"model={model}", f"seed={seed}", f"total_steps={steps}", f"out={folder}")
                cells.append(Cell(env, model, seed, folder, argv, steps))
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
    have = C.to_dict(C.from_dict(saved))

    def flat(d, prefix=""):
        for k, v in d.items():
            if isinstance(v, dict):
                yield from flat(v, f"{prefix}{k}.")
            elif f"{prefix}{k}" not in C.NOT_COMPARED:  # keys that leave the sums unchanged
                yield f"{prefix}{k}", v

    have = dict(flat(have))
    return sorted(k for k, v in flat(want) if have.get(k) != v)


def stale_cells(cells: list[Cell]) -> dict:
    """The cells whose folder holds a run at other settings than the current preset, with
    the settings that differ (every preset is resolved once, before anything runs)."""
    wanted = {cell: C.to_dict(C.parse(list(cell.argv))) for cell in cells}
    return {cell: keys for cell in cells if (keys := differences(cell, wanted[cell]))}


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


def collect(cells: list[Cell], stale: dict) -> list[dict]:
    """One row per (env, model): the finished seeds' results at the current preset."""
    rows = []
    for env in dict.fromkeys(c.env for c in cells):
        for model in dict.fromkeys(c.model for c in cells if c.env == env):
            mine = [c for c in cells if c.env == env and c.model == model]
            results = []
            for c in mine:
                path = c.folder / "eval.json"
                summary = json.loads(path.read_text()) if path.exists() else {}
                if summary.get("status") == "finished" and c not in stale:
                    results.append(summary)
            final = np.array([r["mean_return"] for r in results])
            best = np.array([r["best_mean_return"] for r in results])
            rows.append(
                dict(
                    env=env,
                    model=model,
                    seeds=len(results),
                    of=len(mine),
                    final_mean=float(final.mean()) if results else None,
                    final_std=float(final.std()) if results else None,
                    best_mean=float(best.mean()) if results else None,
                    env_steps=float(np.mean([r["env_steps"] for r in results])) if results else None,
                    wall_s=float(np.mean([r["wall_s"] for r in results])) if results else None,
                    # seeds trained in one program each report the program's wall time
                    program_seeds=max((len(r.get("program_seeds", [])) for r in results), default=0),
                    paper=PAPER_TABLE.get(env, {}).get(model),
                    older_code=sum(not current_code(r) for r in results),
                )
            )
    return rows


def current_code(summary: dict) -> bool:
    """Whether a run's eval.json says this checkout's commit, unmodified, trained it all."""
    now = code_version()
    code = summary.get("code") or [{}]
    return now["commit"] is not None and all(c.get("commit") == now["commit"] and c.get("dirty") is False for c in code)


def markdown(rows: list[dict]) -> str:
    f = lambda v, d=1: "-" if v is None else f"{v:,.{d}f}"
    lines = [
        "| env | model | final return (mean +- std over seeds) | best evaluation (mean over seeds) | env steps | wall per run | paper (Table 1) |",
        "|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        final = "not run" if r["final_mean"] is None else f"{f(r['final_mean'])} +- {f(r['final_std'])}"
        older = f"; {r['older_code']} by older code" if r["older_code"] else ""
        seeds = (
            ""
            if not r["seeds"]
            else f" ({r['seeds']} seed{'s' if r['seeds'] > 1 else ''}{older})"
            if r["seeds"] == r["of"]
            else f" ({r['seeds']} of {r['of']} seeds{older})"
        )
        wall = "-" if r["wall_s"] is None else f"{r['wall_s'] / 60:.1f} min"
        if r["program_seeds"] > 1:
            wall += f" ({r['program_seeds']} seeds in one program)"
        lines.append(
            f"| {r['env']} | {r['model']} | {final}{seeds} | {f(r['best_mean'])} | {plots.format_steps(r['env_steps']) if r['env_steps'] else '-'} "
            f"| {wall} | {f(r['paper'])} |"
        )
    if any(r["older_code"] for r in rows):
        lines += [
            "",
            "n by older code: n of the row's runs were trained by another commit than this checkout's, "
            "by modified files, or before runs recorded their code (eval.json's `code`).",
        ]
    return "\n".join(lines) + "\n"


def csv_text(rows: list[dict]) -> str:
    buf = io.StringIO()
    writer = csv.DictWriter(buf, fieldnames=list(rows[0]) if rows else ["env"])
    writer.writeheader()
    writer.writerows(rows)
    return buf.getvalue()


def plot(env: str, cells: list[Cell], stale: dict, path: Path) -> None:
    """Evaluation return against env steps, a colour per model: the mean over its current
    seeds with their min-max band, and the paper's value dashed."""
    curves = []
    for model in dict.fromkeys(c.model for c in cells if c.env == env):
        runs = []
        for c in cells:
            if c.env == env and c.model == model and (c.folder / "evals.json").exists() and c not in stale:
                evals = json.loads((c.folder / "evals.json").read_text())
                runs.append((np.array([e["env_steps"] for e in evals]), np.array([e["mean_return"] for e in evals])))
        n = min((len(x) for x, _ in runs), default=0)
        curves.append({
            "x": np.mean([x[:n] for x, _ in runs], axis=0) if runs else None,
            "y": np.stack([y[:n] for _, y in runs]) if runs else None,
            "label": f"{LABELS[model]} ({len(runs)} seed{'' if len(runs) == 1 else 's'})" if runs else LABELS[model],
            "reference": PAPER_TABLE.get(env, {}).get(model),
        })  # fmt: skip
    plots.curves_figure(path, env, curves, env=env)


def _parse(argv: list[str]) -> dict:
    options = dict(DEFAULTS)
    for arg in argv:
        key, sep, value = arg.partition("=")
        if not sep or key not in DEFAULTS:
            raise ValueError(f"bad option {arg!r}: give key=value with key one of {sorted(DEFAULTS)}")
        options[key] = value
    envs = [e for e in str(options["envs"]).split(",") if e]
    models = [m for m in str(options["models"]).split(",") if m]
    for env in envs:
        C._check_env(env)
    for model in models:
        C._check(model in C.MODELS, "models", model, str(list(C.MODELS)))
    try:
        seeds = [int(s) for s in str(options["seeds"]).split(",") if s]
        budget = float(options["budget"])
    except ValueError:
        raise ValueError(
            f"seeds={options['seeds']!r} / budget={options['budget']!r}: seeds are integers, budget a number"
        ) from None
    C._check(budget > 0, "budget", budget, "> 0 (a fraction of each preset's env steps)")
    flags = {}
    for name in ("train", "vmap_seeds"):
        flags[name] = str(options[name]).lower()
        C._check(flags[name] in ("true", "false"), name, options[name], "true or false")
    return dict(
        envs=envs,
        models=models,
        seeds=seeds,
        budget=budget,
        out=Path(options["out"]),
        **{k: v == "true" for k, v in flags.items()},
    )


def main(argv: list[str]) -> int:
    try:
        opts = _parse(argv)
        cells = grid(opts["envs"], opts["models"], opts["seeds"], opts["budget"], opts["out"])
        stale = stale_cells(cells)
    except ValueError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    states = {cell: status(cell, stale) for cell in cells}
    for cell in cells:
        if states[cell] == "stale":
            print(
                f"[table] {cell.folder}: trained with other settings than the current preset ({', '.join(stale[cell])}); "
                "left as it is and out of the table: move it away to rerun it",
                flush=True,
            )
        elif states[cell] == "short":
            print(
                f"[table] {cell.folder}: finished at total_steps={_saved_config(cell.folder)['total_steps']} with "
                "the learning rate annealed over it; extending it would not follow the larger budget's schedule: "
                "kept as it is (move it away to rerun it)",
                flush=True,
            )
    failed = []  # (cells, their log)
    for env, model in dict.fromkeys((c.env, c.model) for c in cells) if opts["train"] else ():
        todo = [c for c in cells if (c.env, c.model) == (env, model) and states[c] in ("new", "resume", "extend")]
        fresh = [c for c in todo if states[c] == "new"]
        # Seeds vmapped in one program pay for small programs (the MLP on the state: 1.18x
        # here) and cost for convolutions, whose per-seed kernels XLA's CPU backend runs
        # as grouped convolutions (docs/BENCHMARKS.md).
        together = MODELS[model].encoder is None and not is_bridged(env)
        groups = []
        if opts["vmap_seeds"] and together and len(fresh) > 1:
            groups.append((fresh, train_together(fresh)))
            todo = [c for c in todo if c not in fresh]
        groups += [([cell], train(cell, states[cell])) for cell in todo]
        failed += [(group, log) for group, (code, log) in groups if code != 0]
    from ceril_jax.run_folder import atomic_write

    out = opts["out"]
    out.mkdir(parents=True, exist_ok=True)
    rows = collect(cells, stale)
    atomic_write(out / "table.md", markdown(rows))
    atomic_write(out / "table.csv", csv_text(rows))
    for env in opts["envs"]:
        plot(env, cells, stale, out / f"{env.replace(':', '_')}.png")
    print(markdown(rows))
    for group, log in failed:
        print(f"[table] failed: {', '.join(str(c.folder) for c in group)} (log: {log})", file=sys.stderr)
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
