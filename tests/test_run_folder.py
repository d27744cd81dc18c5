"""Run folders never lose or mix a run: a second run into a folder, resume with overrides,
damaged checkpoints, leftover temporary files, evaluation of folders without a usable
checkpoint, a full disk. Every test starts from a folder the trainer wrote."""

import errno
import hashlib
import json
import shutil
from pathlib import Path

import jax
import numpy as np
import pytest

from ceril_jax import run_folder
from ceril_jax.evaluate import main as evaluate
from ceril_jax.train import main

from tiny import TINY, _checkpoint, _final_params, evaluations, killed_after_each, metrics_rows

pytestmark = pytest.mark.slow  # every test here trains through the CLI

# A small model=state run: 32 decisions an update, one update a chunk, 4 chunks; its
# input normalised, so that checkpoints hold running statistics beside the parameters.
TINY = [*TINY, "model=state", "ppo.normalize_obs=true", "eval_points=2", "total_steps=128"]


def tree_digest(folder: Path) -> dict[str, str]:
    return {
        str(p.relative_to(folder)): hashlib.sha256(p.read_bytes()).hexdigest()
        for p in sorted(folder.rglob("*"))
        if p.is_file()
    }


@pytest.fixture(scope="module")
def finished_run(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("runs") / "first"
    assert main(TINY + [f"out={out}"]) == 0
    return out


def copy_of(run: Path, tmp_path: Path, name: str = "copy") -> Path:
    return Path(shutil.copytree(run, tmp_path / name))


# The processes of one run (TINY's program: six or seven updates, three evaluations),
# each ended right after the n-th write of a name in that process, the next resuming it:
# every write point in turn, the first kills in the chunk of the first evaluation (after
# its checkpoint, then after each of its writes). The host state's window:
# tests/test_bridge.py.
FAULTS = (
    "checkpoint:first",  # before the evaluation's writes: the resume makes them
    "best:1",  # best/ written by that resume, evals.json not
    "evals.json:1",
    "curve.png:2",  # the curve of the next evaluation (the first is drawn on restoring)
    "metrics.csv:1",
    "checkpoint:1",
    "eval.json:1",  # the run complete
)


def test_a_run_killed_after_each_write_resumes_to_the_uninterrupted_run(tmp_path):
    """Ended right after each kind of write in turn and resumed each time, a run is the
    uninterrupted run: its metrics, evaluations, best checkpoint, summary and final
    parameters."""
    _, killed = killed_after_each(tmp_path, TINY + ["eval_points=3", "total_steps=192"], FAULTS)
    assert len(metrics_rows(killed)) >= 6 and len(evaluations(killed)) == 3


def test_second_run_into_a_folder_is_refused_and_touches_nothing(finished_run, tmp_path, capsys):
    out = copy_of(finished_run, tmp_path)
    before = tree_digest(out)
    assert main(TINY + ["seed=3", "total_steps=64", f"out={out}"]) == 2
    err = capsys.readouterr().err
    assert f"out={out} already holds a run" in err and f"resume={out}" in err and "Traceback" not in err
    assert tree_digest(out) == before  # files and checkpoints byte-identical


def test_without_out_runs_are_numbered(tmp_path, monkeypatch):
    from ceril_jax.train import load_config

    monkeypatch.chdir(tmp_path)
    assert load_config(["env=cartpole", "model=state"]).out == str(Path("runs") / "cartpole_state_1")
    (tmp_path / "runs" / "cartpole_state_1").mkdir(parents=True)
    (tmp_path / "runs" / "cartpole_state_7").mkdir()
    (tmp_path / "runs" / "cartpole_state_x").mkdir()  # not a number: ignored
    assert load_config(["env=cartpole", "model=state"]).out == str(Path("runs") / "cartpole_state_8")
    assert load_config(["env=gym:Acrobot-v1", "model=state"]).out == str(Path("runs") / "gym_Acrobot-v1_state_1")


def test_config_records_the_run_folder_without_the_machines_paths(finished_run, tmp_path, monkeypatch):
    """config.yaml holds `out` (and `resume`) relative to the working directory, or by
    the folder's name where it lies elsewhere: a committed run names no path of the
    machine that trained it."""
    from omegaconf import OmegaConf

    def recorded(folder):
        return OmegaConf.load(folder / "config.yaml")

    work = tmp_path / "work"
    copy = copy_of(finished_run, work, "runs")
    monkeypatch.chdir(work)
    assert main([f"resume={copy.absolute()}"]) == 0  # an absolute path under the working directory
    assert (recorded(copy).out, recorded(copy).resume) == ("runs", "runs")
    assert recorded(finished_run).out == "first"  # elsewhere (pytest's folder): its name


def test_resume_applies_allowed_overrides_and_cleans_temporaries(finished_run, tmp_path, capsys):
    out = copy_of(finished_run, tmp_path)
    (out / "metrics.csv.tmp").write_text("half a file")
    orbax_tmp = out / "checkpoints" / "99.orbax-checkpoint-tmp-1765000000000000"  # a save killed midway
    orbax_tmp.mkdir()
    (orbax_tmp / "_CHECKPOINT_METADATA").write_text("{")
    assert main([f"resume={out}", "total_steps=192", "eval_points=6"]) == 0
    err = capsys.readouterr().err
    assert "metrics.csv.tmp" in err and not list(out.glob("*.tmp"))
    assert not orbax_tmp.exists() and 99 not in [int(p.name) for p in (out / "checkpoints").iterdir()]
    config = (out / "config.yaml").read_text()
    assert "total_steps: 192" in config and "eval_points: 6" in config
    updates = [int(float(row.split(",")[0])) for row in (out / "metrics.csv").read_text().splitlines()[1:]]
    first = json.loads((finished_run / "eval.json").read_text())["updates"]
    assert updates == list(range(1, len(updates) + 1)) and len(updates) > first  # continued, no update repeated
    assert json.loads((out / "eval.json").read_text())["env_steps"] >= 192


@pytest.mark.parametrize("override", ["seed=3", "ppo.lr=0.1", "model=ceril", "ppo.num_envs=8"])
def test_resume_refuses_overrides_that_change_the_program(finished_run, tmp_path, capsys, override):
    out = copy_of(finished_run, tmp_path)
    before = tree_digest(out)
    assert main([f"resume={out}", override]) == 2
    err = capsys.readouterr().err
    assert override.split("=")[0] in err and "total_steps" in err  # names the key and the allowed ones
    assert tree_digest(out) == before


def test_a_transient_read_error_sets_no_checkpoint_aside(finished_run, tmp_path, monkeypatch):
    """An error that is no sign of damage (here the disk's EIO while orbax reads) stops
    the resume with its traceback; the checkpoint stays where it is."""
    out = copy_of(finished_run, tmp_path)
    before = tree_digest(out)

    def failing(self, manager, template, step=None):
        raise OSError(errno.EIO, "Input/output error")

    monkeypatch.setattr(run_folder.Checkpoints, "restore", failing)
    with pytest.raises(OSError, match="Input/output error"):
        main([f"resume={out}", "total_steps=192"])
    assert not (out / "damaged").exists()
    assert {k: v for k, v in tree_digest(out).items() if k.startswith("checkpoints")} == {
        k: v for k, v in before.items() if k.startswith("checkpoints")
    }


def test_truncated_latest_checkpoint_resumes_from_the_previous_one(finished_run, tmp_path, capsys):
    damaged, direct = copy_of(finished_run, tmp_path, "damaged"), copy_of(finished_run, tmp_path, "direct")
    latest = max(int(p.name) for p in (damaged / "checkpoints").iterdir())
    for path in (damaged / "checkpoints" / str(latest)).rglob("*"):
        if path.is_file() and path.stat().st_size > 64:
            path.write_bytes(path.read_bytes()[: path.stat().st_size // 2])
    shutil.rmtree(direct / "checkpoints" / str(latest))  # the previous checkpoint, reached directly
    assert main([f"resume={damaged}", "total_steps=192"]) == 0
    err = capsys.readouterr().err
    assert f"checkpoint {damaged / 'checkpoints' / str(latest)} is damaged" in err
    assert (damaged / "damaged" / f"checkpoints-{latest}").is_dir()
    assert main([f"resume={direct}", "total_steps=192"]) == 0
    (step_a, a), (step_b, b) = _final_params(damaged), _final_params(direct)
    assert step_a == step_b > latest
    for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b)):
        np.testing.assert_array_equal(x, y)


def test_a_checkpoint_with_the_statistics_in_params_resumes_and_evaluates(finished_run, tmp_path, capsys):
    """Run folders written before the runner had a `normalizer` field kept the running
    statistics as `params["obs_stats"]`: rewritten in that layout (by hand, from the
    saved trees), a folder resumes to the same parameters and statistics, bitwise, as a
    copy resumed from its own checkpoints, and evaluates."""
    import orbax.checkpoint as ocp

    older, direct = copy_of(finished_run, tmp_path, "older"), copy_of(finished_run, tmp_path, "direct")
    for folder in ("checkpoints", "best"):
        manager = ocp.CheckpointManager((older / folder).absolute())
        for step in manager.all_steps():
            saved = manager.restore(step)
            assert set(saved["normalizer"]) == {"obs"}
            params = {**saved["params"], "obs_stats": saved["normalizer"]["obs"]}
            layout = {**{k: v for k, v in saved.items() if k != "normalizer"}, "params": params}
            shutil.rmtree(older / folder / str(step))
            manager.reload()
            manager.save(step, args=ocp.args.StandardSave(layout), force=True)
            manager.wait_until_finished()
    assert evaluate([f"out={older}", "checkpoint=latest", "episodes=2", "video=false"]) == 0
    assert main([f"resume={older}", "total_steps=192"]) == 0
    assert "damaged" not in capsys.readouterr().err
    assert main([f"resume={direct}", "total_steps=192"]) == 0
    (step_a, a), (step_b, b) = _checkpoint(older), _checkpoint(direct)
    assert step_a == step_b > 4 and float(b["normalizer"]["obs"]["count"]) > 128  # statistics of every update kept
    for x, y in zip(*(jax.tree.leaves((s["params"], s["normalizer"])) for s in (a, b)), strict=True):
        np.testing.assert_array_equal(x, y)


def test_no_good_checkpoint_is_a_named_error(finished_run, tmp_path, capsys):
    out = copy_of(finished_run, tmp_path)
    for path in (out / "checkpoints").rglob("*"):
        if path.is_file() and path.stat().st_size > 64:
            path.write_bytes(b"")
    assert main([f"resume={out}"]) == 2
    err = capsys.readouterr().err
    assert "no usable checkpoint" in err and "Traceback" not in err


def test_evaluate_names_what_is_missing(finished_run, tmp_path, capsys):
    empty = tmp_path / "empty"
    empty.mkdir()
    assert evaluate([f"out={empty}"]) == 2
    assert "not a run folder" in capsys.readouterr().err
    no_checkpoint = tmp_path / "no_checkpoint"
    no_checkpoint.mkdir()
    shutil.copy(finished_run / "config.yaml", no_checkpoint / "config.yaml")
    assert evaluate([f"out={no_checkpoint}"]) == 2
    assert "has no checkpoint" in capsys.readouterr().err
    # A checkpoint of other shapes than the config describes (as from another version).
    other = copy_of(finished_run, tmp_path, "other")
    config = other / "config.yaml"
    config.write_text(config.read_text().replace("- 16\n  - 16", "- 24\n  - 24"))
    assert evaluate([f"out={other}", "video=false"]) == 2
    err = capsys.readouterr().err
    assert "incompatible version" in err and "Traceback" not in err
    future = copy_of(finished_run, tmp_path, "future")
    (future / "config.yaml").write_text((future / "config.yaml").read_text() + "option_from_the_future: 1\n")
    assert evaluate([f"out={future}"]) == 2
    assert "incompatible version" in capsys.readouterr().err


def test_full_disk_stops_the_run_and_keeps_the_last_checkpoint(finished_run, tmp_path, monkeypatch, capsys):
    out = tmp_path / "full"
    real_write = run_folder._write_file
    written = {"metrics": 0}

    def write_until_full(path, data):
        if path.name == "metrics.csv.tmp":
            written["metrics"] += 1
            if written["metrics"] == 3:  # the third chunk's metrics: the disk is full
                raise OSError(errno.ENOSPC, "No space left on device")
        real_write(path, data)

    monkeypatch.setattr(run_folder, "_write_file", write_until_full)
    assert main(TINY + [f"out={out}"]) == 1
    err = capsys.readouterr().err
    assert f"no space left on device writing {out / 'metrics.csv'}" in err and "update 2" in err
    assert not list(out.glob("*.tmp")) and not (out / "eval.json").exists()
    monkeypatch.setattr(run_folder, "_write_file", real_write)
    step, _ = _final_params(out)
    assert step == 2
    assert main([f"resume={out}"]) == 0  # the kept checkpoint continues the run
    assert (
        json.loads((out / "eval.json").read_text())["updates"]
        == json.loads((finished_run / "eval.json").read_text())["updates"]
    )


def test_a_slow_save_puts_no_orbax_warning_on_the_screen(tmp_path, monkeypatch, caplog):
    """Each save waits for its write; orbax counts that wait against the next save and
    warns when it exceeds a second (on a loaded machine, at every checkpoint). The
    threshold set below zero stands for a slow disk."""
    import logging

    from orbax.checkpoint import checkpoint_manager

    monkeypatch.setattr(checkpoint_manager, "_WAIT_FOR_PREV_SAVE_WARNING_THRESHOLD_SECS", -1.0)
    checkpoints = run_folder.Checkpoints(tmp_path / "run")
    tree = {"w": np.arange(3.0)}
    with caplog.at_level(logging.WARNING):
        for step in (1, 2, 3):
            checkpoints.save(checkpoints.latest, step, tree)
    assert checkpoints.latest.all_steps() == [2, 3]
    assert not [r for r in caplog.records if r.levelno >= logging.WARNING], caplog.text
    np.testing.assert_array_equal(checkpoints.restore(checkpoints.latest, tree)["w"], tree["w"])
