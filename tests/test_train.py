"""The training CLI: bad input, output files of every model, resume after SIGKILL."""

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import imageio.v3 as iio
import jax
import jax.numpy as jnp
import numpy as np
import pytest

import ceril_jax
from ceril_jax import config as C
from ceril_jax.train import main

from tiny import TINY, _final_params, _numbers, assert_it_trained

slow = pytest.mark.slow  # the tests that train (the bad-input ones compile nothing)


@pytest.mark.parametrize(
    "arg,needle",
    [
        ("ppo.lrr=0.1", "ppo.lrr"),  # unknown key: named, with the allowed keys
        ("ppo.lr=fast", "ppo.lr"),  # wrong type
        ("ppo.lr=-1", "ppo.lr"),  # out of range
        ("ppo.gamma=1.5", "ppo.gamma"),
        ("env=pong2", "env"),
        ("model=resnet", "model"),
        ("events.threshold_pos=0", "threshold_pos"),
        ("sim.substeps=0", "sim.substeps"),
        ("ppo.minibatch_size=7", "ppo.minibatch_size"),
        ("ppo.proj_sequence=3", "ppo.proj_sequence"),  # does not divide the preset's 32 steps
        ("model=state ppo.proj_sequence=2", "ppo.proj_sequence"),  # no encoder to train on sequences
        ("ppo.proj_fraction=0.3", "ppo.proj_fraction"),  # 0.3 of the preset's 2,048 decisions: no whole minibatch
        ("ppo.proj_fraction=0", "ppo.proj_fraction"),
        ("ppo.proj_minibatch_size=-8", "ppo.proj_minibatch_size"),
        ("ppo.proj_minibatch_size=100", "ppo.proj_minibatch_size"),  # does not divide the 2,048 decisions
        ("model=naturecnn_e ppo.proj_fraction=0.5", "ppo.proj_fraction"),  # trained end to end: no projection epochs
        ("net.head_input=mu", "net.head_input"),
        ("model=state net.head_input=projection", "net.head_input"),  # no projection head to read
        ("net.head_input=features net.head_stack=2", "net.head_stack"),  # stacks projections only
        ("net.sparse_blocks=-1", "net.sparse_blocks"),
        ("eval_deterministic=maybe", "eval_deterministic"),
        ("preset=tuned", "preset"),
        ("model=ceril ppo.normalize_obs=true", "ppo.normalize_obs"),  # the encoder reads events, not mu
        ("ppo.heads_gate=-0.1", "ppo.heads_gate"),
        ("net.head_input=features net.head_stack=1 ppo.heads_gate=0.3", "ppo.heads_gate"),  # heads on no estimate
        ("model=naturecnn_e ppo.heads_gate=0.3", "ppo.heads_gate"),  # trained end to end: the heads always learn
    ],
)
def test_bad_cli_input_names_the_key(arg, needle, capsys, tmp_path):
    assert main([f"out={tmp_path / 'run'}", *arg.split()]) == 2
    err = capsys.readouterr().err
    assert needle in err and "allowed" in err.lower()
    assert not (tmp_path / "run").exists()  # stopped before writing anything


def test_unknown_key_lists_allowed_keys():
    with pytest.raises(ValueError, match="ppo.clip"):
        C.parse(["ppo.cliprange=0.1"])


OUTPUTS = ("config.yaml", "metrics.csv", "eval.json", "evals.json", "curve.png", "checkpoints", "best", "tb")


@slow
@pytest.mark.parametrize("model", ["ceril", "naturecnn", "naturecnn_e", "snn", "state"])
def test_smoke_run_writes_every_output(model, tmp_path):
    out = tmp_path / model
    filmed = model == "state"  # TensorBoard's evaluation image (re-rendered from mu: the cheapest film)
    # ceril: a detached encoder, its own optimiser; a constant rate, so that stopping at
    # half the env steps and resuming follows the straight run exactly
    args = TINY + [f"model={model}"] + (["tb_video_decisions=2"] if filmed else [])
    args += ["ppo.anneal_lr=false"] if model == "ceril" else []
    assert main(args + [f"out={out}"]) == 0
    for name in OUTPUTS:
        assert (out / name).exists(), name
    summary = json.loads((out / "eval.json").read_text())
    for key in ("mean_return", "std_return", "episodes", "env_steps", "wall_s", "best_mean_return", "best_env_steps"):
        assert key in summary
    header = (out / "metrics.csv").read_text().splitlines()[0].split(",")
    for key in (
        "env_steps",
        "decisions",
        "wall_s",
        "episode_return",
        "projection_loss",
        "events_per_frame",
        "steps_per_s",
    ):
        assert key in header
    rows = (out / "metrics.csv").read_text().splitlines()[1:]
    assert len(rows) >= 2 and float(rows[-1].split(",")[1]) >= 64  # 64 env steps, 32 decisions an update
    assert_it_trained(out)
    if model in ("ceril", "naturecnn"):  # reload, evaluate and film (event and RGB inputs)
        from ceril_jax.evaluate import main as evaluate

        sampled = model == "naturecnn"  # the run's greedy default, and sampling asked for on the CLI
        video = ["video_format=gif", "scale=2", "video_decisions=3"]
        assert evaluate([f"out={out}", "episodes=3", *video] + (["deterministic=false"] if sampled else [])) == 0
        result = json.loads((out / "evaluate.json").read_text())
        assert result["episodes"] == 3 and result["deterministic"] is not sampled
        frames = iio.imread(out / "episode.gif")
        # 36 x 36 frames at scale 2, one video frame per sub-step (2 a decision, 3 decisions at most)
        width = 72 + 6 + 72 + 2 if model == "ceril" else 72  # frame | gap | events in a border
        assert frames.shape[2] == width and frames.shape[1] > 72 and 1 <= frames.shape[0] <= 6
        assert (out / "episode.png").stat().st_size > 0
    if filmed:
        assert tensorboard_images(out / "tb") == ["eval_video"] * len(json.loads((out / "evals.json").read_text()))
    code = _yaml(out / "config.yaml")["provenance"]
    assert code == summary["code"] and len(code) == 1 and code[0]["version"] == ceril_jax.__version__
    assert code[0]["commit"] == _git_head()  # None for an installed copy
    cpuinfo = Path("/proc/cpuinfo")  # the CPU it ran on: the same code rounds differently on another
    lines = cpuinfo.read_text().splitlines() if cpuinfo.exists() else []
    name = next((line.split(":", 1)[1].strip() for line in lines if line.startswith("model name")), None)
    assert code[0]["cpu"] and (name is None or code[0]["cpu"].endswith(name))
    if model == "ceril":  # stopped halfway and resumed: both optimiser states come back, bitwise
        halves = tmp_path / "halves"
        assert main(args + ["total_steps=32", f"out={halves}"]) == 0
        assert main([f"resume={halves}", "total_steps=64"]) == 0
        assert len(_yaml(halves / "config.yaml")["provenance"]) == 2  # each process that trained it
        (step_a, params_a), (step_b, params_b) = _final_params(out), _final_params(halves)
        assert step_a == step_b >= 2
        for a, b in zip(jax.tree.leaves(params_a), jax.tree.leaves(params_b), strict=True):
            np.testing.assert_array_equal(a, b)


def _git_head() -> str | None:
    """The commit of the checkout the imported ceril_jax lives in (None: an installed copy)."""
    root = Path(ceril_jax.__file__).resolve().parent.parent
    if not (root / ".git").exists():
        return None
    out = subprocess.run(["git", "-C", str(root), "rev-parse", "HEAD"], capture_output=True, text=True)
    return out.stdout.strip() if out.returncode == 0 else None  # (git refusing the folder: none recorded)


def tensorboard_images(folder: Path) -> list[str]:
    """The tags of the image summaries in TensorBoard event files (TFRecord framing:
    length, its CRC, the Event proto, its CRC)."""
    import struct

    from tensorboardX.proto import event_pb2

    tags = []
    for path in sorted(folder.glob("events.out.tfevents.*")):
        data, i = path.read_bytes(), 0
        while i < len(data):
            (length,) = struct.unpack("<Q", data[i : i + 8])
            event = event_pb2.Event.FromString(data[i + 12 : i + 12 + length])
            tags += [v.tag for v in event.summary.value if v.HasField("image")]
            i += 16 + length
    return tags


@slow
def test_sigterm_saves_a_checkpoint_and_exits_cleanly(tmp_path):
    out = tmp_path / "term"
    env = dict(os.environ, JAX_PLATFORMS="cpu")
    proc = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "ceril_jax.train",
            *TINY,
            "model=state",
            "total_steps=100000",
            "eval_points=1",
            f"out={out}",
        ],
        env=env,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    deadline = time.time() + 120
    while time.time() < deadline and not (out / "metrics.csv").exists():
        time.sleep(0.05)
    proc.send_signal(signal.SIGTERM)
    stdout, _ = proc.communicate(timeout=120)
    assert proc.returncode == 0
    summary = json.loads(stdout.strip().splitlines()[-1])
    assert summary["status"].startswith("interrupted")
    assert any((out / "checkpoints").glob("*"))


@slow
def test_irregular_decision_intervals(tmp_path):
    """control.mode=random through the CLI (the event-triggered mode's semantics:
    tests/test_ppo.py, on the trainer's own rollout)."""
    out = tmp_path / "random"
    args = TINY + ["model=state", "control.mode=random", "control.min_substeps=1", f"out={out}"]
    assert main(args) == 0
    import csv

    rows = list(csv.DictReader(open(out / "metrics.csv")))
    steps = [float(r["env_steps"]) - (float(rows[i - 1]["env_steps"]) if i else 0) for i, r in enumerate(rows)]
    decisions = [float(r["decisions"]) for r in rows]
    # env_steps counts sub-steps in units of N = 2 (total_steps=64 of them: 3 updates of
    # 32 decisions). Intervals uniform on {1, 2} sub-steps average 1.5, 0.75 of N; over
    # 96 decisions the ratio's std is 0.5 / 2 / sqrt(96) = 0.026, so the window is about
    # 6 std each side (intervals all of 1 sub-step give 0.5, fixed ones 1.0).
    assert sum(decisions) == 96
    assert 0.6 < sum(steps) / sum(decisions) < 0.9


@slow
def test_seeds_in_one_program_equal_their_runs_alone(tmp_path):
    """seeds=0,1 trains both seeds in one vmapped program: each seed's folder holds what
    its run alone writes, up to float reassociation."""
    args = TINY + ["model=state", "total_steps=128"]
    group = tmp_path / "group"
    assert main(args + ["seeds=0,1", f"out={group}"]) == 0
    finals = []
    for seed in (0, 1):
        alone = tmp_path / f"alone{seed}"
        assert main(args + [f"seed={seed}", f"out={alone}"]) == 0
        mine = group / f"seed{seed}"
        # its own config, its folder recorded by name (pytest's folder lies outside the working directory)
        assert C.from_dict(_yaml(mine / "config.yaml")) == C.parse(args + [f"seed={seed}", f"out={mine.name}"])
        a, b = _numbers(alone / "metrics.csv"), _numbers(mine / "metrics.csv")
        assert a.keys() == b.keys() and len(a["update"]) == len(b["update"]) >= 2
        for k in a.keys() - {"wall_s", "steps_per_s"}:
            np.testing.assert_allclose(b[k], a[k], rtol=1e-4, atol=1e-6, err_msg=k)
        step_a, params_a = _final_params(alone)
        step_b, params_b = _final_params(mine)
        assert step_a == step_b == len(a["update"])
        for x, y in zip(jax.tree.leaves(params_a), jax.tree.leaves(params_b)):
            np.testing.assert_allclose(y, x, rtol=1e-4, atol=1e-6)
        evals_a, evals_b = (json.loads((f / "evals.json").read_text()) for f in (alone, mine))
        assert [e["mean_return"] for e in evals_a] == pytest.approx([e["mean_return"] for e in evals_b], abs=1e-3)
        assert json.loads((mine / "eval.json").read_text())["program_seeds"] == [0, 1]
        finals.append(params_b)
    assert not np.allclose(jax.tree.leaves(finals[0])[0], jax.tree.leaves(finals[1])[0])  # two seeds, two runs
    from ceril_jax import fingerprint  # the first update again, in the vmapped program it ran in

    assert fingerprint.same_numbers(group / "seed1")


@pytest.mark.parametrize(
    "args,needle",
    [
        ("seeds=0,x", "bad option 'seeds'"),
        ("seeds=0,0", "each seed once"),
        ("seeds=0,1 seed=2", "seed= cannot be given with seeds="),
        ("seeds=0,1 env=pong", "host-bridged"),
        ("seeds=0,1 sim.disturbance.target=leg", "sim.disturbance.target"),  # a check that needs the env
    ],
)
def test_bad_seeds_are_named_before_anything_is_written(args, needle, capsys, tmp_path):
    assert main([f"out={tmp_path / 'runs'}", *args.split()]) == 2
    assert needle in capsys.readouterr().err
    assert not (tmp_path / "runs").exists()


def _yaml(path: Path) -> dict:
    from omegaconf import OmegaConf

    return OmegaConf.to_container(OmegaConf.load(path))


def _poison_one_parameter(params, update):
    """params with its first array NaN from update 3 on."""
    leaves, tree = jax.tree.flatten(params)
    leaves[0] = jnp.where(update >= 3, jnp.nan, leaves[0])
    return jax.tree.unflatten(tree, leaves)


@slow
@pytest.mark.parametrize(
    "poison,named",
    [
        ("loss", "metric loss"),
        ("projection_loss", "metric projection_loss"),  # the encoder's loss alone (a detached encoder)
        ("parameter", "parameters or optimiser state, e.g. params/params/heads/"),  # named by its key path
    ],
)
def test_non_finite_values_stop_the_run_and_keep_the_last_finite_checkpoint(
    poison, named, tmp_path, monkeypatch, capsys
):
    """From update 3 on, a NaN in one metric or in one parameter array: the run stops
    naming the update and what went non-finite; nothing of update 3 is written."""
    from ceril_jax.ppo import trainer as T

    real = T._learn

    def poisoned(setup, runner, *args):  # inside the update, as a diverging step would be
        params, opt_state, metrics = real(setup, runner, *args)
        done = runner.update + 1
        if poison == "parameter":
            return _poison_one_parameter(params, done), opt_state, metrics
        return params, opt_state, {**metrics, poison: jnp.where(done >= 3, jnp.nan, metrics[poison])}

    monkeypatch.setattr(T, "_learn", poisoned)
    out = tmp_path / "nan"
    # cache=false: the CLI's traced programs on disk are those of the package's files, not of this patch
    assert main(TINY + ["model=state", "total_steps=256", "eval_points=1", "cache=false", f"out={out}"]) == 1
    err = capsys.readouterr().err
    assert "non-finite values at update 3 (" + named in err, err
    assert "the last finite checkpoint (update 2) is kept" in err
    assert sorted(int(p.name) for p in (out / "checkpoints").iterdir()) == [1, 2]
    assert len((out / "metrics.csv").read_text().splitlines()) == 1 + 2 and not (out / "eval.json").exists()


@slow
@pytest.mark.parametrize("where", ["train_chunk", "evaluate"])
def test_a_programming_error_keeps_its_traceback(where, tmp_path, monkeypatch):
    """A shape bug in the compiled programs is raised as itself (a traceback, a non-zero
    exit from the CLI), not turned into a one-line stop or a bad-option error."""
    from ceril_jax.ppo import trainer as T

    real = T.make_train

    def broken(cfg, *args, **kwargs):
        trainer = real(cfg, *args, **kwargs)
        bug = jax.jit(lambda *args: (jnp.ones(3) @ jnp.ones(4), args))  # mismatched shapes
        return trainer._replace(**{where: bug})

    monkeypatch.setattr(T, "make_train", broken)
    with pytest.raises(TypeError, match="dot_general"):  # cache=false: see the test above
        main(TINY + ["model=state", "cache=false", f"out={tmp_path / 'bug'}"])


@slow
def test_the_first_screen_holds_only_the_projects_lines(tmp_path):
    """A plain CartPole run on a machine without a display: stderr holds the trainer's own
    lines and nothing from the libraries it imports (MuJoCo's warp notice, SDL's
    XDG_RUNTIME_DIR error)."""
    env = {k: v for k, v in os.environ.items() if not k.startswith(("SDL_", "DISPLAY", "WAYLAND"))}
    out = subprocess.run(
        [
            sys.executable,
            "-m",
            "ceril_jax.train",
            "env=cartpole",
            "model=state",
            "total_steps=2048",
            f"out={tmp_path / 'r'}",
        ],
        env=dict(env, JAX_PLATFORMS="cpu"),
        capture_output=True,
        text=True,
    )
    assert out.returncode == 0, out.stderr[-2000:]
    lines = [line for line in out.stderr.splitlines() if line.strip()]
    assert lines and all(line.startswith(("run folder: ", "training on cpu", "compiled in ")) for line in lines), lines
    printed = [json.loads(line) for line in out.stdout.splitlines() if line.strip()]  # the summary alone
    assert len(printed) == 1 and printed[0]["status"] == "finished"
    # The run stops at its budget, not at the end of its last chunk (10 updates, 2,560
    # decisions): 2,048 env steps and less than one more update of 8 envs x 32 decisions.
    assert 2048 <= printed[0]["env_steps"] < 2048 + 256


@slow
def test_a_second_run_loads_its_programs_from_the_compilation_cache(tmp_path, monkeypatch):
    """The CLI keeps its compiled programs in `cache_dir`, and their traced programs: a
    second run of the same program traces and compiles none of them and computes the
    same numbers, those of the program traced in Python (`fingerprint`); a damaged traced
    program is traced again; `cache=false` uses no cache. Each run records when its clock
    and its first update started (`setup_s`, `start_s`)."""
    import re

    env = {k: v for k, v in os.environ.items() if not k.startswith("JAX_PERSISTENT_CACHE_MIN")}
    cache = tmp_path / "cache"

    def run(name, *extra):
        out = tmp_path / name
        argv = [*TINY, "model=state", "total_steps=32", f"cache_dir={cache}", f"out={out}", *extra]
        done = subprocess.run(
            [sys.executable, "-m", "ceril_jax.train", *argv], capture_output=True, text=True, env=env, timeout=600
        )
        assert done.returncode == 0, done.stderr
        screen = re.search(r"compiled in [\d.]+ s \(([^)]*)\); first update at ([\d.]+) s", done.stderr)
        assert screen, done.stderr
        summary = json.loads((out / "eval.json").read_text())
        # The screen prints the recorded time to one decimal.
        assert f"{summary['start_s']:.1f}" == screen.group(2)
        assert 0 < summary["setup_s"] < summary["start_s"]
        hits, looked_up = summary["cached_programs"]
        traced = (
            f"{hits} of {looked_up} from the cache, {summary['traced_programs_read']} of 2 traced programs from disk"
        )
        assert screen.group(1) == ("cache=false" if "cache=false" in extra else traced)
        return _numbers(out / "metrics.csv"), screen.group(1)

    def same(a, b):
        for key in a.keys() - {"wall_s", "steps_per_s"}:
            np.testing.assert_array_equal(b[key], a[key], err_msg=key)

    first, cold = run("cold")
    assert cold == "0 of 2 from the cache, 0 of 2 traced programs from disk" and any(cache.iterdir())
    second, warm = run("warm")
    assert warm == "2 of 2 from the cache, 2 of 2 traced programs from disk"
    same(first, second)
    from ceril_jax import fingerprint  # the first update of the program traced in this process

    assert fingerprint.same_numbers(tmp_path / "warm")
    traced = sorted((cache / "traced").iterdir())
    assert len(traced) == 2
    traced[0].write_bytes(traced[0].read_bytes()[:100])  # a write cut short
    damaged, screen = run("damaged")
    assert screen.endswith(", 1 of 2 traced programs from disk")
    same(first, damaged)
    _, off = run("off", "cache=false")
    assert off == "cache=false"
    # From Python the process may have patched the code: it traces its own programs.
    from ceril_jax import compile_cache, train

    monkeypatch.setattr(compile_cache, "_folder", [cache])  # as the CLI's enable(cache_dir) sets it
    argv = [*TINY, "model=state", "total_steps=32", f"cache_dir={cache}", f"out={tmp_path / 'python'}"]
    assert train.run(C.parse(argv), progress=False)["traced_programs_read"] == 0
