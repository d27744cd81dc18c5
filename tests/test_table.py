"""`python -m ceril_jax.table` and the presets it runs."""

import json

import pytest

from ceril_jax import config as C
from ceril_jax import plots, table

# The CERiL authors' PPO settings (their stable-baselines3 configuration), written out:
# n_envs, n_steps, lr, gamma, gae_lambda, n_epochs, clip, ent_coef, batch size.
AUTHORS = {
    "cartpole": (8, 32, 1e-3, 0.98, 0.8, 20, 0.2, 0.0, 256),
    "pendulum": (4, 1024, 1e-3, 0.9, 0.95, 10, 0.2, 0.0, 256),
    "mountaincar": (16, 16, 3e-4, 0.99, 0.95, 4, 0.2, 0.0, 64),
    "pong": (8, 128, 2.5e-4, 0.98, 0.8, 4, 0.1, 0.01, 256),
}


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
    grid = ["envs=cartpole", "seeds=0,1", "budget=0.004", f"out={tmp_path}"]  # 2,880 env steps a run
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
    assert f"{mean:,.1f} +-" in row and "(2 seeds in one program)" in row
    assert (tmp_path / "table.csv").read_text().startswith("env,model,seeds")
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
    assert "(1 of 2 seeds" in (tmp_path / "table.md").read_text()
    # A larger budget: the state preset anneals its rate over the budget, so the finished
    # run is not extended (its schedule ended at the smaller one) and stays in the table.
    assert table.main(["envs=cartpole", "seeds=0", "budget=0.008", f"out={tmp_path}", "models=state"]) == 0
    printed = capsys.readouterr().out
    assert "python -m ceril_jax.train" not in printed and "annealed over it" in printed
    assert "| cartpole | state | " in printed and "not run" not in printed
    # train=false: the table only; naturecnn has no run and trains none.
    assert table.main(grid + ["models=state,naturecnn", "train=false"]) == 0
    assert "| cartpole | naturecnn | not run |" in (tmp_path / "table.md").read_text()
    assert not (tmp_path / "runs" / "cartpole" / "naturecnn").exists()


def test_table_names_a_bad_option(capsys, tmp_path):
    assert table.main(["models=resnet", f"out={tmp_path}"]) == 2
    assert "models" in capsys.readouterr().err
    assert not any(tmp_path.iterdir())


def test_rows_say_how_many_runs_older_code_trained(tmp_path, monkeypatch):
    """A run whose eval.json names this checkout's commit, unmodified, is current; one by
    another commit, by modified files, or with no code recorded is counted in its row."""
    monkeypatch.setattr(table, "code_version", lambda: {"version": "0.1.0", "commit": "abc", "dirty": False})
    codes = [
        [{"version": "0.1.0", "commit": "abc", "dirty": False}],
        [{"version": "0.1.0", "commit": "abc", "dirty": False}, {"version": "0.1.0", "commit": "old", "dirty": False}],
        [{"version": "0.1.0", "commit": "abc", "dirty": True}],
        None,  # written before runs recorded their code
    ]
    cells = table.grid(["cartpole"], ["state"], range(len(codes)), 1.0, tmp_path)
    for cell, code in zip(cells, codes):
        cell.folder.mkdir(parents=True)
        summary = {"status": "finished", "mean_return": 1.0, "best_mean_return": 1.0, "env_steps": 10, "wall_s": 1}
        cell.folder.joinpath("eval.json").write_text(json.dumps(summary | ({"code": code} if code else {})))
    (row,) = table.collect(cells, {})
    assert row["older_code"] == 3 and row["seeds"] == 4
    assert "(4 of 5 seeds; 3 by older code)" in table.markdown([row | {"of": 5}])
    assert "(4 seeds; 3 by older code)" in table.markdown([row])
    assert "older code" not in table.markdown([row | {"older_code": 0}])
