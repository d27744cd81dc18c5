"""The gymnasium host bridge: parity with the pure-JAX CartPole and with gymnasium's own
Pong frames, jit and vmap, auto-reset, and the error cases (also inside the trainer)."""

import json
from pathlib import Path

import ale_py
import gymnasium as gym
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from ceril_jax import events as ev
from ceril_jax import sim
from ceril_jax.run_folder import decode_host_state, encode_host_state
from ceril_jax.sim.gym_bridge import PONG_LABELS, HostEnvError, host_seed
from ceril_jax.train import main

from tiny import assert_it_trained, killed_after_each, metrics_rows

LUMA = np.array([0.299, 0.587, 0.114], np.float32)  # BT.601, as PIL's "L"


class _Toy(gym.Env):
    """A 2-action walk that can fail: `fail_at` steps after reset its `step` raises."""

    metadata = {"render_modes": ["rgb_array"], "render_fps": 50}

    def __init__(self, render_mode=None, fail_at=10**9):
        self.action_space = gym.spaces.Discrete(2)
        self.observation_space = gym.spaces.Box(-np.inf, np.inf, (1,), np.float32)
        self.fail_at, self.state, self.t = fail_at, np.zeros(1), 0

    def reset(self, seed=None, options=None):
        super().reset(seed=seed)
        self.state, self.t = np.zeros(1), 0
        return self.state.astype(np.float32), {}

    def step(self, action):
        self.t += 1
        if self.t >= self.fail_at:
            raise FloatingPointError("toy emulator fault")
        self.state = self.state + (1 if action else -1)
        return self.state.astype(np.float32), 1.0, False, self.t >= 20, {}

    def render(self):
        image = np.zeros((16, 16, 3), np.uint8)
        image[:, int(self.state[0]) % 16] = 255
        return image


class _NoRender(_Toy):
    metadata = {"render_modes": ["human"], "render_fps": 50}


gym.register_envs(ale_py)  # gymnasium's own Pong, the reference
gym.register("CerilTest/Toy-v0", entry_point=_Toy)
gym.register("CerilTest/Failing-v0", entry_point=_Toy, kwargs={"fail_at": 6})
gym.register("CerilTest/NoRender-v0", entry_point=_NoRender)


def test_cartpole_bridge_matches_pure_jax_cartpole():
    """Same internal state, same actions: the same physics, rewards and flags, for 3
    envs stepped under jit(vmap), through termination; then the host's auto-reset."""
    bridge = sim.make("gym:CartPole-v1", substeps=1, resolution=16)
    jax_env = sim.make("cartpole", substeps=1, resolution=16)
    keys = jax.random.split(jax.random.PRNGKey(3), 3)
    b_state = jax.jit(jax.vmap(bridge.reset))(keys)
    j_state = jax.vmap(jax_env.reset_to)(b_state.info["physics"])
    b_step = jax.jit(jax.vmap(bridge.step))
    j_step = jax.jit(jax.vmap(jax_env.step))
    # A policy that lets the pole fall (push the way it leans... the wrong way).
    rng = np.random.default_rng(0)
    ended = np.zeros(3, bool)
    for t in range(200):  # noqa: B007 (t is read after the loop)
        action = jnp.asarray(np.where(rng.random(3) < 0.8, 1, 0), jnp.int32)
        b_state, j_state = b_step(b_state, action), j_step(j_state, action)
        live = ~ended
        np.testing.assert_allclose(b_state.info["physics"][live], j_state.info["physics"][live], atol=1e-5)
        np.testing.assert_array_equal(b_state.reward[live], j_state.reward[live])
        np.testing.assert_array_equal(b_state.info["terminated"][live], j_state.info["terminated"][live])
        np.testing.assert_array_equal(b_state.info["truncated"][live], j_state.info["truncated"][live])
        np.testing.assert_array_equal(b_state.done[live], j_state.done[live])
        now = live & (np.asarray(j_state.done) > 0)
        if now.any():
            # The host reset the ended env at once: `restart` starts from the new
            # episode's first state, a fresh CartPole start (|q| <= 0.05).
            fresh = jax.vmap(bridge.restart)(b_state, keys)
            q = np.asarray(fresh.info["physics"])[now]
            assert np.all(np.abs(q) <= 0.05) and not np.allclose(q, b_state.info["physics"][now])
            assert np.all(np.asarray(fresh.info["substep"])[now] == 0)
        ended |= now
        if ended.all():
            break
    assert ended.all() and t > 5


def _reference_pong(seed, actions, frames_per_action):
    """gymnasium's own Pong: RGB renders, the grey observations (`obs_type="grayscale"`,
    a second env of the same seed) and the RAM, frame by frame."""
    env = gym.make("ALE/Pong-v5", frameskip=1, render_mode="rgb_array")
    grey_env = gym.make("ALE/Pong-v5", frameskip=1, obs_type="grayscale")
    env.reset(seed=seed)
    grey_env.reset(seed=seed)
    frames, greys, rams = [], [], []
    for a in actions:
        for _ in range(frames_per_action):
            env.step(int(a))
            greys.append(grey_env.step(int(a))[0])
            frames.append(np.asarray(env.render()))
            rams.append(env.unwrapped.ale.getRAM().astype(np.float32) / 128 - 1)
    env.close()
    grey_env.close()
    return np.stack(frames), np.stack(greys), np.stack(rams)


def test_pong_frames_equal_gymnasiums_render_and_grey_observation():
    n = 3
    actions = [2, 2, 3, 0, 5, 1, 4, 2, 3, 3]
    key = jax.random.PRNGKey(11)
    grey = sim.make("pong", substeps=n, resolution=(210, 160))
    rgb = sim.make("pong", substeps=n, resolution=(210, 160), rgb=True, physics_index=PONG_LABELS)
    step_g, step_c = jax.jit(grey.step), jax.jit(rgb.step)
    s_g, s_c = jax.jit(grey.reset)(key), jax.jit(rgb.reset)(key)
    got_g, got_c, got_mu, got_labels = [], [], [], []
    for a in actions:
        s_g, s_c = step_g(s_g, a), step_c(s_c, a)
        got_g.append(s_g.obs)
        got_c.append(s_c.obs)
        got_mu.append(s_g.info["frame_physics"])
        got_labels.append(s_c.info["frame_physics"])
    want, want_grey, ram = _reference_pong(int(host_seed(key)), actions, n)
    # Exactly gymnasium's pixels, RGB and ALE's grey (the [0, 1] scaling is one float32
    # rounding away).
    np.testing.assert_array_equal(np.rint(np.concatenate(got_c) * 255).astype(np.uint8), want)
    np.testing.assert_array_equal(np.rint(np.concatenate(got_g) * 255).astype(np.uint8), want_grey)
    np.testing.assert_array_equal(np.concatenate(got_mu), ram)
    np.testing.assert_array_equal(np.concatenate(got_labels), ram[:, list(PONG_LABELS)])
    assert np.ptp(want) > 0 and grey.state_size == 128


def test_pong_preset_resizes_and_feeds_the_event_camera():
    env = ev.wrap(sim.make("pong"))
    keys = jax.random.split(jax.random.PRNGKey(0), 2)
    state = jax.jit(jax.vmap(env.reset))(keys)
    step = jax.jit(jax.vmap(env.step))
    counts = []
    for _ in range(15):  # the serve: the ball appears and moves
        state = step(state, jnp.array([2, 3]))
        counts.append(np.asarray(state.info["n_events"]))
    assert state.obs.shape == (2, 4, 84, 84, 2)
    assert np.sum(counts) > 0


def numpy_resize_operator(n_in: int, n_out: int) -> np.ndarray:
    """Antialiased linear resampling as a matrix [n_out, n_in], written out: output j's
    centre at (j + 0.5) s - 0.5 input pixels (s = n_in / n_out), a triangle of half-width
    max(s, 1) around it, the weights normalised to sum 1."""
    s = n_in / n_out
    x = np.arange(n_in)
    weights = np.maximum(0.0, 1.0 - np.abs(x[None, :] - ((np.arange(n_out) + 0.5) * s - 0.5)[:, None]) / max(s, 1.0))
    return weights / weights.sum(axis=1, keepdims=True)


def test_resize_is_antialiased_linear_resampling():
    """The bridge's resize against the triangle filter written out in NumPy (float64,
    rows then columns): Pong's host grey frames, Pong's RGB frames, and a classic-control
    env's RGB render made grey (BT.601)."""
    rng = np.random.default_rng(0)
    cases = [
        ("pong", False, (2, 210, 160)),
        ("pong", True, (2, 210, 160, 3)),
        ("gym:CartPole-v1", False, (2, 400, 600, 3)),
    ]
    for name, rgb, shape in cases:
        x = rng.integers(0, 256, shape).astype(np.uint8)
        env = sim.make(name, resolution=(84, 60), rgb=rgb)
        image = x.astype(np.float64) / 255
        image = image @ LUMA.astype(np.float64) if len(shape) == 4 and not rgb else image
        rows, cols = numpy_resize_operator(shape[1], 84), numpy_resize_operator(shape[2], 60)
        want = np.einsum("oh,bhw...,pw->bop...", rows, image, cols)
        np.testing.assert_allclose(env.process(x), np.clip(want, 0, 1), atol=2e-5)


@pytest.mark.parametrize("name", ["pong", "gym:CartPole-v1"])
def test_saved_host_state_continues_the_episodes_exactly(name):
    """A host state saved after some decisions and put back into a new env object (a
    resumed process) gives the same frames, rewards and mu as stepping on: through
    CartPole's host auto-resets (its generator restored), and for Pong the emulator with
    its RNG, without sticky actions (ALE does not save the action a sticky repeat
    applies: with them, about a quarter of the envs differ from the first frame on)."""
    pong = dict(resolution=(21, 16), gym_kwargs={"repeat_action_probability": 0.0})
    options = dict(substeps=4, **(pong if name == "pong" else dict(resolution=8)))
    keys = jax.random.split(jax.random.PRNGKey(5), 8)
    actions = np.random.default_rng(0).integers(0, 2 if name != "pong" else 6, (40, 8))

    def run(env, state, steps):
        step = jax.jit(jax.vmap(env.step))
        out = []
        for a in steps:
            state = step(state, jnp.asarray(a, jnp.int32))
            out.append((state.obs, state.reward, state.done, state.info["next_physics"]))
        return state, [np.stack(field) for field in zip(*out)]

    env = sim.make(name, **options)
    state, _ = run(env, jax.jit(jax.vmap(env.reset))(keys), actions[:15])
    saved = env.host_state(int(state.pipeline_state.token[0]))
    assert saved is not None and env.host_state(int(state.pipeline_state.token[0]) - 1) is None
    _, want = run(env, state, actions[15:])

    resumed = sim.make(name, **options)  # a new process: its own host vector, reset, then restored
    jax.jit(jax.vmap(resumed.reset))(jax.random.split(jax.random.PRNGKey(9), 8))
    on_disk = decode_host_state(encode_host_state(saved))  # as the run folder writes and reads it
    assert resumed.restore_host_state(on_disk)  # exact
    _, got = run(resumed, state, actions[15:])
    for a, b in zip(want, got):
        np.testing.assert_array_equal(a, b)
    assert name == "pong" or np.any(want[2]), "no episode ended after the restore"
    if name == "pong":  # v5's sticky actions: restored, but said not to be exact
        sticky = sim.make(name, substeps=4, resolution=(21, 16))
        first = jax.jit(sticky.reset)(keys[0])
        assert not sticky.restore_host_state(sticky.host_state(int(first.pipeline_state.token)))


def test_irregular_intervals_step_each_env_its_own_frames():
    env = sim.make("gym:CerilTest/Toy-v0", substeps=4, resolution=16)
    state = jax.vmap(env.reset)(jax.random.split(jax.random.PRNGKey(0), 2))
    state = jax.jit(jax.vmap(lambda s, a, k: env.step(s, a, num_substeps=k)))(
        state, jnp.array([1, 1]), jnp.array([4, 2])
    )
    np.testing.assert_array_equal(state.info["frame_valid"], [[1, 1, 1, 1], [1, 1, 0, 0]])
    np.testing.assert_array_equal(state.reward, [4.0, 2.0])
    np.testing.assert_array_equal(state.info["physics"][:, 0], [4.0, 2.0])
    np.testing.assert_array_equal(state.info["substep"], [4, 2])


def test_truncation_resets_on_the_host_with_fresh_seeds():
    env = sim.make("gym:CerilTest/Toy-v0", substeps=4, resolution=16)
    state = env.reset(jax.random.PRNGKey(0))
    step = jax.jit(env.step)
    for _ in range(5):  # 20 host steps: the toy's time limit
        state = step(state, 1)
    assert bool(state.info["truncated"]) and not bool(state.info["terminated"]) and float(state.done) == 1.0
    assert float(state.info["physics"][0]) == 20.0 and float(state.info["next_physics"][0]) == 0.0


@pytest.mark.parametrize(
    "name,needle",
    [
        ("gym:NoSuchEnv-v7", "NoSuchEnv-v7"),
        ("gym:CerilTest/NoRender-v0", "rgb_array"),
        ("gym:", "gym:<gymnasium id>"),
    ],
)
def test_bad_env_names_are_clear_errors(name, needle):
    with pytest.raises(ValueError, match=needle):
        sim.make(name)


def test_a_state_cannot_be_stepped_twice():
    env = sim.make("gym:CerilTest/Toy-v0", substeps=2, resolution=16)
    first = env.reset(jax.random.PRNGKey(0))
    step = jax.jit(env.step)
    step(first, 1)
    with pytest.raises(Exception, match="stepped only once"):
        jax.block_until_ready(step(first, 1))


def test_bad_physics_index_is_a_clear_error():
    with pytest.raises(ValueError, match="physics_index"):
        sim.make("gym:CartPole-v1", physics_index=(4,))


def test_importing_the_package_changes_nothing_outside_it():
    """No side effects on import: SDL's video driver is set and ALE's ids registered
    where a host env is made, not when `ceril_jax` is imported."""
    import os
    import subprocess
    import sys

    code = (
        "import os, gymnasium as gym, ceril_jax.sim, ceril_jax.train, ceril_jax.gym\n"
        "print('SDL_VIDEODRIVER' in os.environ, 'ALE/Pong-v5' in gym.registry)\n"
        "ceril_jax.sim.make('pong', resolution=(21, 16))\n"
        "print('SDL_VIDEODRIVER' in os.environ, 'ALE/Pong-v5' in gym.registry)\n"
    )
    env = {k: v for k, v in os.environ.items() if k not in ("SDL_VIDEODRIVER", "DISPLAY", "WAYLAND_DISPLAY")}
    out = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, check=True)
    assert out.stdout.split() == ["False", "False", "True", "True"]


def test_host_error_names_env_and_step():
    env = sim.make("gym:CerilTest/Failing-v0", substeps=2, resolution=16)
    state = env.reset(jax.random.PRNGKey(0))
    step = jax.jit(env.step)
    state = step(state, 1)
    state = step(state, 1)
    assert env.fault is None
    with pytest.raises(Exception, match=r"CerilTest/Failing-v0.*raised during step 2.*toy emulator fault"):
        jax.block_until_ready(step(state, 1))
    # XLA carries the text out of the callback; the env keeps the error itself, typed, for the trainer
    assert isinstance(env.fault, HostEnvError) and isinstance(env.fault.__cause__, FloatingPointError)
    assert "host env 0" in str(env.fault)


def test_a_program_error_that_quotes_a_host_message_is_not_a_host_fault(tmp_path):
    """The trainer stops on a host env's own error only: a runtime error of the program
    whose text merely reads like one keeps its traceback."""
    from ceril_jax import train

    def failing(*args):
        raise jax.errors.JaxRuntimeError("host env 0 raised during step 3 (frame 3 of its episode): a quote")

    program = train._Program([train.load_config(BRIDGED_STATE + [f"out={tmp_path / 'run'}"])])
    with pytest.raises(jax.errors.JaxRuntimeError, match="a quote"):
        program._guarded([0], failing)


TINY = [
    "sim.height=16",
    "sim.width=16",
    "sim.substeps=2",
    "ppo.num_envs=2",
    "ppo.num_steps=4",
    "ppo.minibatch_size=8",
    "ppo.epochs=1",
    "updates_per_chunk=1",
    "eval_points=1000",
    "eval_episodes=2",
    "net.channels=[4,8,8]",
    "net.kernels=[4,2,2]",
    "net.strides=[2,1,1]",
    "net.features=16",
    "net.hidden=[16,16]",
]


def test_trainer_runs_on_a_bridged_env(tmp_path):
    out = tmp_path / "cartpole"
    assert main(TINY + ["env=gym:CartPole-v1", "model=ceril", "total_steps=24", f"out={out}"]) == 0
    summary = json.loads((out / "eval.json").read_text())
    assert summary["episodes"] == 2 and summary["env_steps"] >= 24
    # The final evaluation replayed in gymnasium itself: the same seeds, each decision's
    # action held for its 2 frames, rewards summed until the episode ends.
    from ceril_jax.evaluate import load_run
    from ceril_jax.ppo.trainer import make_policy, run_episodes
    from ceril_jax.run_folder import evaluation_key

    setup, runner = load_run(out, "latest")
    key = jax.random.fold_in(evaluation_key(0), summary["updates"])
    policy = make_policy(setup, runner.policy_params, deterministic=True)
    record = lambda before, after, out, action, alive: {"action": action}  # noqa: E731
    returns, rows = run_episodes(setup, policy, key, 2, setup.max_decisions, record=record)
    seeds = [int(host_seed(k)) for k in jax.random.split(jax.random.split(key)[0], 2)]
    replayed = []
    for i, seed in enumerate(seeds):
        env, total = gym.make("CartPole-v1"), 0.0
        env.reset(seed=seed)
        for action in np.asarray(rows["action"])[:, i]:
            ended = False
            for _ in range(2):
                _, reward, terminated, truncated, _ = env.step(int(action))
                total += reward
                if ended := terminated or truncated:
                    break
            if ended:
                break
        replayed.append(total)
    np.testing.assert_allclose(np.asarray(returns), replayed)
    assert summary["mean_return"] == pytest.approx(np.mean(replayed))
    assert_it_trained(out)


def test_trainer_saves_its_checkpoint_when_the_host_env_fails(tmp_path, capsys):
    out = tmp_path / "fail"
    code = main(TINY + ["env=gym:CerilTest/Failing-v0", "model=state", "total_steps=64", f"out={out}"])
    err = capsys.readouterr().err
    assert code == 1
    assert "CerilTest/Failing-v0" in err and "raised during step" in err and "checkpoint saved" in err
    assert any((out / "checkpoints").iterdir()) and not (out / "eval.json").exists()


def test_events_control_is_refused_for_host_envs(capsys, tmp_path):
    assert main(["env=pong", "control.mode=events", f"out={tmp_path / 'x'}"]) == 2
    assert "control.mode" in capsys.readouterr().err


BRIDGED_STATE = TINY + ["env=gym:CartPole-v1", "model=state", "ppo.num_steps=16", "ppo.minibatch_size=16"]


@pytest.mark.slow
def test_a_bridged_run_killed_between_its_host_state_and_checkpoint_resumes(tmp_path):
    """The next checkpoint's host state written, the checkpoint not: the resume restores
    the checkpoint before and puts back the host state saved beside it (CartPole's
    episodes go on where they were, so the metrics are the uninterrupted run's), and
    keeps the host states of the last two checkpoints. The other write points:
    tests/test_run_folder.py (a pure-JAX run, whose programs the compilation cache holds)."""
    args = BRIDGED_STATE + ["ppo.normalize_obs=true", "eval_points=3", "total_steps=192"]
    _, killed = killed_after_each(tmp_path, args, ("checkpoint:1", "host_state:1"))
    rows = len(metrics_rows(killed))
    kept = sorted(p.name for p in (killed / "host_state").iterdir())
    assert kept == [f"{u}.process0.json" for u in (rows - 1, rows)]


def test_a_crafted_host_state_runs_no_code_on_resume(tmp_path, capsys):
    """Host state is read as data: a pickle that would write a file when loaded, put
    where the run's host state is (and where older versions kept it), is not loaded; the
    resume starts new episodes and says why."""
    import pickle

    marker = tmp_path / "pwned"

    class Payload:
        def __reduce__(self):
            return (Path.write_text, (marker, "ran"))

    out = tmp_path / "run"
    assert main(BRIDGED_STATE + ["eval_points=1", "total_steps=64", f"out={out}"]) == 0
    saved = max((out / "host_state").iterdir(), key=lambda p: int(p.name.split(".")[0]))
    crafted = pickle.dumps(Payload())
    saved.write_bytes(crafted)
    saved.with_suffix(".pkl").write_bytes(crafted)
    capsys.readouterr()
    assert main([f"resume={out}", "total_steps=128"]) == 0
    assert not marker.exists()
    said = [line for line in capsys.readouterr().err.splitlines() if "new episodes" in line]
    assert len(said) == 1 and "unusable" in said[0] and str(saved) in said[0]


def test_host_env_that_cannot_save_its_state_resumes_with_new_episodes(tmp_path, capsys):
    out = tmp_path / "toy"
    args = BRIDGED_STATE + ["env=gym:CerilTest/Toy-v0", "eval_points=1"]
    assert main(args + ["total_steps=64", f"out={out}"]) == 0
    assert not (out / "host_state").exists()  # nothing saved for it
    capsys.readouterr()
    assert main([f"resume={out}", "total_steps=160"]) == 0
    said = [line for line in capsys.readouterr().err.splitlines() if "new episodes" in line]
    assert len(said) == 1 and "CerilTest/Toy-v0" in said[0] and "cannot save" in said[0]
    rows = metrics_rows(out)
    assert [int(r["update"]) for r in rows] == list(range(1, len(rows) + 1)) and float(rows[-1]["env_steps"]) >= 160
    assert json.loads((out / "eval.json").read_text())["status"] == "finished"
