"""`python -m ceril_jax.table` and the presets it runs."""

import json

import pytest

from ceril_jax import cli, plots, provenance, table
from ceril_jax import config as C

from tiny import TINY

# The CERiL authors' PPO settings (their stable-baselines3 configuration), written out:
# n_envs, n_steps, lr, gamma, gae_lambda, n_epochs, clip, ent_coef, batch size.
AUTHORS = {
    "cartpole": (8, 32, 1e-3, 0.98, 0.8, 20, 0.2, 0.0, 256),
    "pendulum": (4, 1024, 1e-3, 0.9, 0.95, 10, 0.2, 0.0, 256),
    "mountaincar": (16, 16, 3e-4, 0.99, 0.95, 4, 0.2, 0.0, 64),
    "pong": (8, 128, 2.5e-4, 0.98, 0.8, 4, 0.1, 0.01, 256),
}


def write_finished_run(folder, argv, final: float) -> None:
    """A finished run's folder as the trainer leaves it, trained at `argv`'s settings."""
    from omegaconf import OmegaConf

    folder.mkdir(parents=True)
    OmegaConf.save(OmegaConf.create(C.to_dict(C.parse(list(argv)))), folder / "config.yaml")
    (folder / "eval.json").write_text(json.dumps({"status": "finished", "mean_return": final}))
    (folder / "evals.json").write_text(json.dumps([{"mean_return": final, "env_steps": 1000.0}]))


@pytest.mark.parametrize("env", sorted(AUTHORS))
@pytest.mark.parametrize("model", ["ceril", "state"])
def test_paper_preset_is_the_authors_table(env, model):
    if env == "pong" and model == "state":
        pytest.skip("Pong's state is RAM; the row is the same")
    p = C.parse([f"env={env}", f"model={model}", "preset=paper"]).ppo
    got = (p.num_envs, p.num_steps, p.lr, p.gamma, p.gae_lambda, p.epochs, p.clip, p.ent_coef, p.minibatch_size)
    assert got == AUTHORS[env]
    assert (p.vf_coef, p.max_grad_norm, p.proj_coef, p.anneal_lr, p.normalize_obs) == (0.5, 0.5, 1.0, False, False)


def test_best_preset_differs_by_model_and_the_command_line_wins():
    ceril = C.parse(["env=cartpole", "model=ceril"])
    state = C.parse(["env=cartpole", "model=state"])
    assert ceril.net.head_input == "projection" and ceril.ppo.epochs == 10
    assert state.net.head_input == "features" and state.ppo.anneal_lr
    assert ceril.total_steps == state.total_steps  # one budget per env
    assert C.parse(["env=mountaincar", "model=state"]).ppo.normalize_obs
    assert not C.parse(["env=mountaincar", "model=ceril"]).ppo.normalize_obs
    assert C.parse(["env=cartpole", "model=ceril", "ppo.epochs=3"]).ppo.epochs == 3


def test_format_steps():
    assert [plots.format_steps(x) for x in (0, 500, 200_000, 1_200_000, 2_000_000, 41_500)] == [
        "0",
        "500",
        "200k",
        "1.2M",
        "2M",
        "41.5k",
    ]


@pytest.mark.slow
def test_table_trains_writes_and_skips_finished_runs(tmp_path, capsys):
    grid = ["envs=cartpole", "seeds=0,1", "budget=0.002", f"out={tmp_path}"]  # 1,440 env steps a run
    assert table.main(grid + ["models=state"]) == 0
    printed = capsys.readouterr().out
    assert printed.count(": new: python -m ceril_jax.train") == 1 and "seeds=0,1 " in printed  # one program
    for seed in (0, 1):
        folder = tmp_path / "runs" / "cartpole" / "state" / f"seed{seed}"
        for name in ("config.yaml", "evals.json", "eval.json"):
            assert (folder / name).exists(), name
    summaries = [json.loads((tmp_path / "runs/cartpole/state" / f"seed{s}" / "eval.json").read_text()) for s in (0, 1)]
    row = next(
        line for line in (tmp_path / "table.md").read_text().splitlines() if line.startswith("| cartpole | state |")
    )
    mean = sum(s["mean_return"] for s in summaries) / 2
    assert f"| {mean:,.1f} [" in row and "(2 seeds in one program)" in row
    assert (tmp_path / "table.csv").read_text().startswith("env,model,seed_set,seed_list,seeds")
    assert (tmp_path / "cartpole.png").stat().st_size > 10_000
    # Again: nothing to train; a run whose settings no longer match the preset is left alone.
    config = tmp_path / "runs/cartpole/state/seed1/config.yaml"
    config.write_text(config.read_text().replace("gae_lambda: 0.95", "gae_lambda: 0.5"))
    before = config.read_text()
    # A key that does not change the sums (the block-sparse budget) leaves a run current.
    speed_only = tmp_path / "runs/cartpole/state/seed0/config.yaml"
    assert "sparse_blocks: 16" in speed_only.read_text()
    speed_only.write_text(speed_only.read_text().replace("sparse_blocks: 16", "sparse_blocks: 32"))
    assert table.main(grid + ["models=state"]) == 0
    printed = capsys.readouterr().out
    assert "python -m ceril_jax.train" not in printed and "seed1: trained with other settings" in printed
    assert "seed0: trained with other settings" not in printed
    assert "ppo.gae_lambda" in printed and config.read_text() == before
    assert "| tuning 0,1, 1 finished" in (tmp_path / "table.md").read_text()
    # A larger budget: the state preset anneals its rate over the budget, so the finished
    # run is not extended (its schedule ended at the smaller one) and stays in the table.
    assert table.main(["envs=cartpole", "seeds=0", "budget=0.004", f"out={tmp_path}", "models=state"]) == 0
    printed = capsys.readouterr().out
    assert "python -m ceril_jax.train" not in printed and "annealed over it" in printed
    assert "| cartpole | state | " in printed and "not run" not in printed
    # train=false: the table only; naturecnn has no run and trains none.
    assert table.main(grid + ["models=state,naturecnn", "train=false"]) == 0
    assert "| cartpole | naturecnn | tuning 0,1, 0 finished | not run |" in (tmp_path / "table.md").read_text()
    assert not (tmp_path / "runs" / "cartpole" / "naturecnn").exists()


def test_the_papers_ceril_is_a_row_beside_the_recipe(tmp_path):
    """`ceril:paper`, a default row on the pure-JAX envs (not Pong's column), trains the
    paper's model: the heads on the encoder's detached features, no integral channel,
    no stacked estimates, the authors' PPO table (AUTHORS, above), into its own folder."""
    cells = table.grid(["cartpole", "pong"], (), [100], 1.0, tmp_path)
    assert [c.model for c in cells if c.env == "cartpole"] == [*C.MODELS, "ceril:paper"]
    assert [c.model for c in cells if c.env == "pong"] == list(C.MODELS)
    (paper,) = [c for c in cells if c.model == "ceril:paper"]
    assert paper.folder == tmp_path / "runs" / "cartpole" / "ceril_paper" / "seed100"
    cfg = C.parse(list(paper.argv))
    assert (cfg.model, cfg.seed, cfg.out) == ("ceril", 100, str(paper.folder))
    assert (cfg.net.head_input, cfg.net.head_stack, cfg.net.integrate, cfg.net.hidden) == ("features", 1, 0.0, (64, 64))
    assert cfg.net.detach_encoder is not False and C.REGISTRY["ceril"].detached  # the projection loss alone
    p = cfg.ppo
    got = (p.num_envs, p.num_steps, p.lr, p.gamma, p.gae_lambda, p.epochs, p.clip, p.ent_coef, p.minibatch_size)
    assert got == AUTHORS["cartpole"] and not p.anneal_lr and p.encoder_lr is None
    recipe = C.parse(list(next(c for c in cells if (c.env, c.model) == ("cartpole", "ceril")).argv))
    assert recipe.net.head_input == "projection"  # the row beside it is the recipe's
    row = table._row("cartpole", "ceril:paper", "held-out", [paper], [])
    assert row["paper"] == 438.8 and "| cartpole | ceril:paper | held-out 100, 0 finished |" in table.markdown([row])


def test_the_committed_paper_ceril_runs_are_the_paper_preset():
    """Every committed `ceril:paper` run (results/runs/<env>/ceril_paper/) was trained at
    the paper's model as `preset=paper` reads today: its saved config holds the authors'
    PPO table (AUTHORS, above) and the heads on the encoder's detached features, and no
    compared setting differs from `model=ceril preset=paper` at its seed."""
    from pathlib import Path

    from omegaconf import OmegaConf

    saved = sorted((Path(__file__).parents[1] / "results/runs").glob("*/ceril_paper/seed*/config.yaml"))
    assert saved, "the table's ceril:paper row has no committed run"
    for path in saved:
        values = OmegaConf.to_container(OmegaConf.load(path))
        cfg = C.from_dict(values)
        p = cfg.ppo
        got = (p.num_envs, p.num_steps, p.lr, p.gamma, p.gae_lambda, p.epochs, p.clip, p.ent_coef, p.minibatch_size)
        assert (cfg.model, cfg.preset, got) == ("ceril", "paper", AUTHORS[cfg.env]), path
        design = (cfg.net.head_input, cfg.net.head_stack, cfg.net.integrate, p.anneal_lr, p.encoder_lr)
        assert design == ("features", 1, 0.0, False, None), path
        preset = C.parse([f"env={cfg.env}", "model=ceril", "preset=paper", f"seed={cfg.seed}", f"out={cfg.out}"])
        want, have = (C.compared_settings(C.to_dict(c)) for c in (preset, cfg))
        assert {k: have[k] for k in want if have.get(k) != want[k]} == {}, path


@pytest.mark.parametrize("env", ["cartpole", "pendulum", "mountaincar"])
def test_the_ladder_climbs_from_the_papers_model_to_the_recipe(env, monkeypatch):
    """experiments/ladder.py: the first rung is `ceril:paper`'s config, each rung adds
    words to the one before it, and the last one is the recipe (`preset=best`) itself,
    reached from the one before it by PPO settings alone."""
    from pathlib import Path

    monkeypatch.syspath_prepend(str(Path(__file__).resolve().parent.parent / "experiments"))
    import ladder

    def config(words):
        cfg = C.to_dict(C.parse([f"env={env}", "model=ceril", *words]))
        return {k: v for k, v in cfg.items() if k != "preset"}

    rungs = ladder.rungs(env)
    assert rungs[0] == ("the paper's model", ())
    assert config(["preset=paper"]) == config(["preset=paper", *rungs[0][1]])
    for (_, before), (_, after) in zip(rungs, rungs[1:]):
        assert after[: len(before)] == before and len(after) > len(before)
    assert config(["preset=paper", *rungs[-1][1]]) == config(["preset=best"])
    assert rungs[-1][0] == ladder.REST and len(rungs) >= 6
    assert all(word.startswith("ppo.") for word in rungs[-1][1][len(rungs[-2][1]) :])  # as REST's name says


def test_the_ladder_leaves_out_a_rung_trained_at_other_settings(tmp_path, monkeypatch, capsys):
    """A rung's folder whose run was trained at other settings than the rung's (a recipe
    changed since) is neither counted in the ladder nor trained over."""
    from pathlib import Path

    monkeypatch.syspath_prepend(str(Path(__file__).resolve().parent.parent / "experiments"))
    import ladder

    argv = ["envs=cartpole", "seeds=0", f"out={tmp_path}", "train=false"]
    (_, _, current), (_, _, changed) = ladder.cells(cli.parse(ladder.Options, argv))[:2]
    for cell, extra, final in ((current, [], 100.0), (changed, ["ppo.epochs=3"], 200.0)):
        write_finished_run(cell.folder, [*cell.argv, *extra], final)
    saved = (changed.folder / "config.yaml").read_text()
    assert ladder.main(argv) == 0
    printed = capsys.readouterr().out
    assert "| cartpole | the paper's model | 1 of 1 | 100.0 |" in printed
    assert "| cartpole | normalised targets | 0 of 1 | not run |" in printed
    assert f"{changed.folder}: trained with other settings than its rung (ppo.epochs)" in printed
    assert (changed.folder / "config.yaml").read_text() == saved
    # the last rung, the recipe itself, is the table's run of that seed, not a copy of it
    *_, (_, name, last) = ladder.cells(cli.parse(ladder.Options, [*argv, f"table={tmp_path}"]))
    assert name == ladder.REST and last.folder == tmp_path / "runs" / "cartpole" / "ceril" / "seed0"


def test_time_to_solve_keeps_a_start_pair_trained_at_other_settings(tmp_path, monkeypatch, capsys):
    """A finished cold/warm pair of the README's command is reused only while its runs
    are at the command's settings: after a preset change the pair is named and kept, not
    reported as the new preset's times (and not trained over)."""
    from pathlib import Path

    monkeypatch.syspath_prepend(str(Path(__file__).resolve().parent.parent / "benchmarks"))
    import time_to_solve

    def pair(out, *extra):
        folders = {start: out / "time_to_solve_starts" / start / "seed0" for start in ("cold", "warm")}
        for folder in folders.values():
            write_finished_run(folder, ["env=cartpole", "seed=0", *extra], 500.0)
        return folders

    current = pair(tmp_path / "current")
    assert time_to_solve.cold_and_warm(tmp_path / "current", 0, train=True) == current  # finished: reused
    changed = pair(tmp_path / "changed", "events.threshold_pos=0.3")
    saved = (changed["cold"] / "config.yaml").read_text()
    assert time_to_solve.cold_and_warm(tmp_path / "changed", 0, train=True) == {}
    printed = capsys.readouterr().out
    assert "time_to_solve_starts/cold/seed0: trained with other settings than the README's main command" in printed
    assert "(events.threshold_pos)" in printed
    assert (changed["cold"] / "config.yaml").read_text() == saved


def test_table_names_a_bad_option(capsys, tmp_path):
    assert table.main(["models=resnet", f"out={tmp_path}"]) == 2
    assert "models" in capsys.readouterr().err
    assert not any(tmp_path.iterdir())


@pytest.mark.slow
def test_rows_count_the_runs_this_code_would_not_train_to_their_numbers(tmp_path, monkeypatch):
    """A run is current when this code trains its first update to the numbers it
    recorded; one run per group that started on the same code is trained again, the
    verdict kept per training-code digest; a run without the record is older code; a
    changed constant in the PPO loss changes the first update's numbers."""
    import dataclasses
    import shutil

    from ceril_jax import fingerprint
    from ceril_jax.ppo import losses
    from ceril_jax.train import main as train

    cells = table.grid(["cartpole"], ["state"], [10, 11, 12], 1.0, tmp_path)
    first, twin, unrecorded = (c.folder for c in cells)
    assert train([*TINY, "model=state", "seed=10", f"out={first}"]) == 0
    recorded = json.loads((first / "eval.json").read_text())["first_update"]
    assert recorded["update"] == 1 and "wall_s" not in recorded
    from omegaconf import OmegaConf

    saved = OmegaConf.load(first / "config.yaml")  # as a clean checkout records it (this one may be modified)
    saved.provenance = [{"version": "0.1.0", "commit": "c0ffee", "dirty": False}]
    OmegaConf.save(saved, first / "config.yaml")
    shutil.copytree(first, twin)  # the same commit started it: its group's check is the first's
    shutil.copytree(first, unrecorded)
    summary = json.loads((unrecorded / "eval.json").read_text())
    (unrecorded / "eval.json").write_text(json.dumps({k: v for k, v in summary.items() if k != "first_update"}))
    (unrecorded / "metrics.csv").unlink()

    same = {first: fingerprint.SAME, twin: fingerprint.SAME}
    assert table.code_verdicts(cells, {}, tmp_path) == same
    kept = json.loads((tmp_path / table.FINGERPRINTS).read_text())
    digest = provenance.training_code_digest()
    assert list(kept) == [digest] and list(kept[digest].values()) == [fingerprint.SAME]
    (row,) = table.collect(cells, {}, same)
    assert row["older_code"] == 1 and "| other 10-12; 3 short of the budget; 1 by older code |" in table.markdown([row])
    (row,) = table.collect(cells, {}, {first: fingerprint.SAME, twin: fingerprint.ANOTHER_CPU})
    assert "; 1 by older code; 1 not checked on this CPU |" in table.markdown([row])

    def refuse(folder):
        raise AssertionError("trained again although the verdict is kept")

    with monkeypatch.context() as patch:  # a rebuild on the same code trains nothing
        patch.setattr(fingerprint, "verdict", refuse)
        assert table.code_verdicts(cells, {}, tmp_path) == same

    terms = losses.ppo_terms  # one constant of the loss changed: the numbers change
    monkeypatch.setattr(losses, "ppo_terms", lambda *a: terms(*a[:5], dataclasses.replace(a[5], vf_coef=0.51)))
    assert not fingerprint.same_numbers(first)


def test_a_rebuild_stopped_while_it_checks_keeps_the_verdicts_it_reached(tmp_path, monkeypatch):
    """Each run's first update is trained again in turn (a minute or more each): a rebuild
    stopped part way keeps the verdicts it had, and the next one checks only the rest."""
    from omegaconf import OmegaConf

    from ceril_jax import fingerprint

    cells = table.grid(["cartpole"], ["state"], [10, 11], 1.0, tmp_path)
    for cell in cells:  # two runs started on modified files: each checked on its own
        cell.folder.mkdir(parents=True)
        OmegaConf.save(
            OmegaConf.create({"provenance": [{"commit": "c0ffee", "dirty": True}]}), cell.folder / "config.yaml"
        )
        (cell.folder / "eval.json").write_text(json.dumps({"first_update": {"update": 1.0, "loss": 0.5 + cell.seed}}))
    first, second = (c.folder for c in cells)
    checked = []

    class Stopped(Exception):  # the rebuild stopped (a kill, Ctrl-C) while it checks the second
        pass

    def stopped_at_the_second(folder):
        checked.append(folder)
        if folder == second:
            raise Stopped
        return fingerprint.SAME

    monkeypatch.setattr(fingerprint, "verdict", stopped_at_the_second)
    with pytest.raises(Stopped):
        table.code_verdicts(cells, {}, tmp_path)
    assert checked == [first, second]
    kept = json.loads((tmp_path / table.FINGERPRINTS).read_text())[provenance.training_code_digest()]
    assert [name.split()[0] for name in kept] == ["runs/cartpole/state/seed10"] and list(kept.values()) == ["same"]

    checked.clear()
    monkeypatch.setattr(fingerprint, "verdict", lambda folder: checked.append(folder) or fingerprint.OLDER)
    assert table.code_verdicts(cells, {}, tmp_path) == {first: fingerprint.SAME, second: fingerprint.OLDER}
    assert checked == [second]


def test_the_first_update_is_compared_exactly_on_its_cpu_and_to_rounding_on_another(tmp_path, monkeypatch):
    """XLA compiles for the host's CPU: on the CPU the run started on its first update
    must come back exactly (else older code); on another (or an unrecorded) one, to
    float rounding, and beyond it this CPU cannot tell."""
    from omegaconf import OmegaConf

    from ceril_jax import fingerprint

    recorded = {"update": 1.0, "loss": 12.343714714050293, "value_loss": 24.700597763061523, "approx_kl": 0.0057361}
    (tmp_path / "eval.json").write_text(json.dumps({"first_update": recorded}))

    def verdict(cpu, factor):
        code = {"version": "0.1.0", "commit": "c0ffee", "dirty": False} | ({} if cpu is None else {"cpu": cpu})
        OmegaConf.save(OmegaConf.create({"seed": 0, "provenance": [code]}), tmp_path / "config.yaml")
        again = dict(recorded, value_loss=recorded["value_loss"] * factor)
        monkeypatch.setattr(fingerprint, "first_row", lambda folder: again)
        return fingerprint.verdict(tmp_path)

    here = provenance.cpu()
    assert verdict(here, 1.0) == "same" and verdict(here, 1 + 1e-6) == "older code"  # its own CPU: exactly
    assert verdict("another CPU", 1 + 1e-6) == verdict(None, 1 - 1e-6) == "same"  # another: to rounding
    assert verdict("another CPU", 1.01) == verdict(None, 0.99) == "another CPU"


def test_pong_milestones_answer_the_papers_statements(tmp_path):
    """The return at the first evaluation at or past 0.6M and 1.0M decisions, per model
    over its runs (finished or in flight), and the two statements answered from the
    means; a run in flight and one short of the budget are said in the main table."""
    evals = {  # (model, seed): [(env steps, greedy return)]
        ("ceril", 0): [(500_000, -19.0), (600_000, -12.0), (1_000_000, -8.0), (1_200_000, -7.0)],
        ("ceril", 1): [(620_000, -14.0), (1_050_000, -6.0)],  # in flight past 1.05M
        ("naturecnn", 0): [(610_000, -15.0), (1_010_000, -2.0)],
    }
    cells = table.grid(["pong"], ["ceril", "naturecnn"], [0, 1], 1.0, tmp_path)
    for cell in cells:
        points = evals.get((cell.model, cell.seed))
        if points is None:
            continue
        cell.folder.mkdir(parents=True)
        cell.folder.joinpath("evals.json").write_text(
            json.dumps([{"update": i, "env_steps": x, "mean_return": y} for i, (x, y) in enumerate(points)])
        )
        cell.folder.joinpath("metrics.csv").write_text(f"update,env_steps\n1,{points[-1][0]}\n")
    done = tmp_path / "runs/pong/ceril/seed0/eval.json"
    done.write_text(json.dumps({"status": "finished", "mean_return": -7.0, "best_mean_return": -7.0,
                                "env_steps": 1_200_000, "wall_s": 1}))  # fmt: skip
    rows = {r["model"]: r for r in table.milestone_rows(cells, {}, "pong")}
    assert rows["ceril"][600_000][0] == -13.0 and rows["ceril"][600_000][3] == 2  # (-12 - 14) / 2
    assert rows["ceril"][1_000_000][0] == -7.0 and rows["naturecnn"][1_000_000][:1] == (-2.0,)
    text = table.milestone_markdown("pong", list(rows.values()))
    assert "ahead of every other approach at 0.6M? Yes: -13.0 against -15.0 for naturecnn" in text
    assert "passed CERiL by 1M? Yes: -2.0 against -7.0" in text
    unrun = table.milestone_markdown("pong", [*rows.values(), {"model": "snn", 600_000: None, 1_000_000: None}])
    assert (
        "0.6M? Yes of those with runs: -13.0 against -15.0 for naturecnn, the best of the others (snn: no run" in unrun
    )
    ram = {"model": "state", 600_000: (-11.0, -12.0, -10.0, 1), 1_000_000: None}  # ahead, but reads the RAM
    beside = table.milestone_markdown("pong", [*rows.values(), ram])
    assert "Yes: -13.0 against -15.0 for naturecnn, the best of the others; the MLP on the RAM (state)" in beside
    assert beside.split("approaches: ")[1].startswith("-11.0.")
    (row, nature) = table.collect(cells, {})
    assert row["in_flight"] == "1,050k" and row["seeds"] == 1 and nature["in_flight"] == "1,010k"
    assert "in flight at 1,050k" in table.markdown([row])
    short = table.collect(table.grid(["pong"], ["ceril"], [0], 2.0, tmp_path), {})[0]  # twice the budget
    assert short["short"] == 1 and "1 short of the budget" in table.markdown([short])


def test_aggregates_with_known_values():
    """NumPy references worked by hand: the IQM cuts floor(n / 4) scores at each end; the
    bootstrap of two scores draws means 0, 0.5 and 1 (1/4, 1/2, 1/4): the 95% interval is
    [0, 1]; the sample std has ddof 1."""
    assert table.stats.iqm([8, 1, 7, 2, 6, 3, 5, 4]) == 4.5  # the mean of 3, 4, 5, 6
    assert table.stats.iqm([1, 2, 3, 4, 100]) == 3.0  # 2, 3, 4
    assert table.stats.iqm([1, 2, 9]) == 4.0  # n < 4: nothing cut
    assert table.stats.mean_ci([0.0, 1.0]) == (0.5, 0.0, 1.0)
    assert table.stats.sample_std([1.0, 3.0]) == pytest.approx(2**0.5) and table.stats.sample_std([5.0]) == 0.0
    scores = [[0.2, 1.1], [0.5, 0.9]]  # runs x envs
    assert list(table.stats.score_distribution(scores, [0.0, 0.5, 1.0])) == [1.0, 0.5, 0.25]


def test_aggregates_equal_rliables():
    """The mean's bootstrap interval, the IQM and the score distribution against rliable
    itself (its `stats` extra): the interval within 2% of the scores' range (both are
    50,000 random resamples), the others exactly."""
    pytest.importorskip("rliable", reason="rliable is not installed (pip install -e '.[stats]')")
    import numpy as np
    from rliable import library, metrics

    rng = np.random.default_rng(7)
    for n in (3, 5, 10):
        scores = rng.normal(100.0, 30.0, n)
        mean, low, high = table.stats.mean_ci(scores)
        points, intervals = library.get_interval_estimates(
            {"m": scores[:, None]}, lambda x: np.array([np.mean(x)]), reps=50_000, random_state=np.random.RandomState(0)
        )
        assert mean == pytest.approx(points["m"][0])
        tolerance = 0.02 * np.ptp(scores)
        assert abs(low - intervals["m"][0, 0]) < tolerance and abs(high - intervals["m"][1, 0]) < tolerance
        assert table.stats.iqm(scores) == pytest.approx(metrics.aggregate_iqm(scores[:, None]))
    matrix = rng.uniform(-0.2, 1.4, (5, 3))
    taus = np.linspace(0, 1.5, 31)
    np.testing.assert_allclose(table.stats.score_distribution(matrix, taus), library.score_distributions(matrix, taus))


def test_best_is_read_at_the_scheduled_points():
    """Evaluations every 50 steps of a 1,000-step budget, read at 4 points: the first
    evaluation at or past 250, 500, 750 and 1,000 steps; a run evaluated at two points
    only gives its best of two."""
    evals = [{"env_steps": 50.0 * i, "mean_return": float(i % 7)} for i in range(1, 21)]
    # at 250, 500, 750, 1000 steps: evaluations 5, 10, 15, 20, returns 5, 3, 1, 6
    assert table.scheduled_best(evals, 1000, points=4) == (6.0, 4)
    assert table.scheduled_best(evals[:19], 1000, points=4) == (5.0, 3)  # none at or past 1000
    sparse = [{"env_steps": 520.0, "mean_return": 2.0}, {"env_steps": 1010.0, "mean_return": 1.0}]
    assert table.scheduled_best(sparse, 1000, points=4) == (2.0, 2)


def test_seed_sets_by_name(tmp_path, capsys):
    assert cli.parse(table.Options, ["seeds=tuning,held-out"]).seed_list == [0, 1, 2, 100, 101, 102, 103, 104]
    assert cli.parse(table.Options, ["seeds=held-out,7"]).seed_list == [100, 101, 102, 103, 104, 7]
    for bad in ("seeds=heldout", "seeds=0,0", "seeds=tuning,1"):
        assert table.main([bad, f"out={tmp_path}"]) == 2
        assert "seeds=" in capsys.readouterr().err
    cells = table.grid(["cartpole"], ["state"], [1, 100, 7], 1.0, tmp_path)
    assert [c.seed_set for c in cells] == ["tuning", "held-out", "other"]


@pytest.mark.parametrize("env_id", ["CartPole-v1", "Pendulum-v1", "MountainCar-v0"])
def test_random_policy_returns_are_gymnasiums(env_id):
    """The normalisation's 0, measured again: 100 episodes of uniform actions in gymnasium
    (episode i reset with seed i, the action space seeded 0)."""
    import gymnasium as gym
    import numpy as np

    env = gym.make(env_id)
    env.action_space.seed(0)
    returns = []
    for episode in range(100):
        env.reset(seed=episode)
        total, done = 0.0, False
        while not done:
            _, reward, terminated, truncated, _ = env.step(env.action_space.sample())
            total, done = total + reward, terminated or truncated
        returns.append(total)
    name = env_id.split("-")[0].lower()
    assert table.RANDOM_RETURN[name] == pytest.approx(np.mean(returns), abs=0.05)
