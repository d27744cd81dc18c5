"""`ceril_jax.gym`: the JAX envs behind gymnasium's `make` / `make_vec`, against
gymnasium's own envs and checkers."""

import subprocess
import sys

import gymnasium as gym
import numpy as np
import pytest

import ceril_jax.gym  # noqa: F401  (registers ceril_jax/<id>)

IDS = ["CartPole-v1", "Pendulum-v1", "MountainCar-v0"]
SMALL = {"substeps": 2, "resolution": (16, 24)}  # small frames: few compile-heavy shapes


def in_reset_range(env_id: str, obs: np.ndarray) -> bool:
    """Whether `obs` [n, ...] lies where gymnasium's reset puts an episode's first state."""
    if env_id == "CartPole-v1":
        return bool(np.all(np.abs(obs) <= 0.05))
    if env_id == "Pendulum-v1":
        cos, sin, speed = obs.T
        return bool(np.allclose(cos**2 + sin**2, 1, atol=1e-5) and np.all(np.abs(speed) <= 1))
    return bool(np.all((obs[:, 0] >= -0.6) & (obs[:, 0] <= -0.4) & (obs[:, 1] == 0)))


@pytest.mark.parametrize("env_id", IDS)
def test_vector_env_steps_equal_gymnasiums_vector_env(env_id):
    """`obs="state"`, one sub-step: from gymnasium's reset states, with the same actions,
    the same observations, rewards and done flags for 210 steps (past Pendulum's and
    MountainCar's 200-step limit), and on the step after a done both reset that env
    (NEXT_STEP: reward 0, flags false, a first state); ours then takes gymnasium's."""
    n = 3
    ours = gym.make_vec(f"ceril_jax/{env_id}", num_envs=n, obs="state", substeps=1)
    theirs = gym.make_vec(env_id, num_envs=n, vectorization_mode="sync")
    assert ours.metadata["autoreset_mode"] == theirs.metadata["autoreset_mode"] == gym.vector.AutoresetMode.NEXT_STEP
    states = lambda: np.stack([np.asarray(e.unwrapped.state, np.float64) for e in theirs.envs])  # noqa: E731
    expected, _ = theirs.reset(seed=11)
    got, _ = ours.reset(options={"state": states()})
    np.testing.assert_allclose(got, expected, atol=1e-6)
    theirs.action_space.seed(5)
    ended, previous_done = 0, np.zeros(n, bool)
    for _ in range(210):
        actions = theirs.action_space.sample()
        expected, reward, terminated, truncated, _ = theirs.step(actions)
        got, got_reward, got_terminated, got_truncated, info = ours.step(actions)
        assert ours.observation_space.contains(got)
        np.testing.assert_array_equal(got_terminated, terminated)
        np.testing.assert_array_equal(got_truncated, truncated)
        if previous_done.any():  # the autoreset step
            assert np.all(got_reward[previous_done] == 0) and np.all(reward[previous_done] == 0)
            assert in_reset_range(env_id, got[previous_done]) and in_reset_range(env_id, expected[previous_done])
            got = ours.reset_to(states(), previous_done)  # the same first state as gymnasium's from here
            ended += 1
        # float32 physics against gymnasium's float64: rounding grows along an episode
        # (tests/test_sim.py); a wrong reset or carry would differ by O(1).
        np.testing.assert_allclose(got, expected, atol=1e-2)
        np.testing.assert_allclose(got_reward, reward, atol=1e-2)
        previous_done = terminated | truncated
    assert ended >= 1  # some episode ended and was reset


@pytest.mark.parametrize("obs", ceril_jax.gym.OBS)
def test_spaces_contain_every_observation(obs):
    envs = gym.make_vec("ceril_jax/Pendulum-v1", num_envs=2, obs=obs, render_mode="rgb_array", **SMALL)
    single = gym.make("ceril_jax/Pendulum-v1", obs=obs, **SMALL)
    assert envs.single_observation_space == single.observation_space
    assert envs.observation_space.shape == (2,) + single.observation_space.shape
    assert envs.action_space.shape == (2, 1) and single.action_space.shape == (1,)
    batch, _ = envs.reset(seed=0)
    first, _ = single.reset(seed=0)
    observations = [batch]
    for _ in range(3):
        observations.append(envs.step(envs.action_space.sample())[0])
    for o in observations:
        assert envs.observation_space.contains(o) and all(single.observation_space.contains(x) for x in o)
    assert single.observation_space.contains(first)
    assert envs.render().shape == (2, 16, 24, 3) and envs.render().dtype == np.uint8
    if obs in ("events", "event_frame"):
        assert np.sum(observations[-1]) > 0  # the pendulum moved: events


def test_single_env_passes_gymnasiums_checker():
    from gymnasium.utils.env_checker import check_env

    for obs in ("state", "event_frame"):
        check_env(gym.make("ceril_jax/CartPole-v1", obs=obs, render_mode="rgb_array", **SMALL).unwrapped)


def test_single_env_passes_stable_baselines3s_checker():
    env_checker = pytest.importorskip(
        "stable_baselines3.common.env_checker", reason="stable-baselines3 is not installed (the bench extra)"
    )
    env_checker.check_env(gym.make("ceril_jax/CartPole-v1", obs="event_frame", **SMALL).unwrapped)


def test_seeds_reproduce_and_differ():
    envs = gym.make_vec("ceril_jax/CartPole-v1", num_envs=4, obs="state")
    runs = []
    for seed in (3, 3, 4):
        first, _ = envs.reset(seed=seed)
        steps = [envs.step(np.array([0, 1, 0, 1]))[0] for _ in range(5)]
        runs.append(np.stack([first, *steps]))
    np.testing.assert_array_equal(runs[0], runs[1])
    assert not np.array_equal(runs[0], runs[2])
    assert len({tuple(x) for x in runs[0][0]}) == 4  # every env its own first state


def test_envs_started_from_one_state_draw_their_own_camera_noise():
    """`reset(options={"state": q})` and `reset_to` seed each env's event camera from the
    reset's seed, as a plain reset does: four envs started in the same state see shot
    noise of their own, and the same seed repeats it."""
    envs = gym.make_vec("ceril_jax/CartPole-v1", num_envs=4, obs="event_frame", shot_noise_rate=2.0, **SMALL)
    q = np.array([0.0, 0.0, 0.05, 0.0], np.float32)

    def frames(seed):
        envs.reset(seed=seed, options={"state": q})
        first = [envs.step(np.zeros(4, int))[0] for _ in range(3)]
        envs.reset_to(q, np.ones(4, bool))
        return np.stack(first + [envs.step(np.zeros(4, int))[0] for _ in range(3)])

    a, b = frames(7), frames(7)
    np.testing.assert_array_equal(a, b)
    for t in (0, 3):  # after each way of starting from q
        assert len({x.tobytes() for x in a[t]}) == 4, "envs started from one state share one noise draw"


@pytest.mark.parametrize(
    "options, named",
    [
        ({"obs": "voxels"}, "obs='voxels'"),
        ({"substep": 3}, "['substep']"),
        ({"substeps": 0}, "substeps=0"),
        ({"obs": "events", "threshold_pos": -1.0}, "EventConfig.threshold_pos"),
        ({"obs": "state", "threshold_pos": 0.1}, "['threshold_pos'] need obs='events'"),
        ({"obs": "events", "event_list": -2}, "event_list=-2"),
        ({"crop": (0.5, 0.4, 0.0, 1.0)}, "crop="),
        ({"disturbance_rate": 1.0, "disturbance_magnitude": 0.1, "disturbance_target": "leg"}, "target='leg'"),
    ],
)
def test_a_bad_option_is_an_error_naming_it(options, named):
    for make in (gym.make, lambda i, **o: gym.make_vec(i, num_envs=2, **o)):
        with pytest.raises(ValueError) as error:
            make("ceril_jax/CartPole-v1", **options)
        assert named in str(error.value)
    with pytest.raises(ValueError, match="num_envs=0"):
        gym.make_vec("ceril_jax/CartPole-v1", num_envs=0)


def test_make_imports_the_module_from_the_id():
    code = (
        "import gymnasium as g; e = g.make('ceril_jax.gym:ceril_jax/MountainCar-v0'); print(e.reset(seed=0)[0].shape)"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env={"JAX_PLATFORMS": "cpu"})
    assert out.returncode == 0 and out.stdout.strip() == "(2,)", out.stderr[-1000:]


def test_event_list_reads_in_tonic():
    """The step's events through tonic's own transforms: as many events as the count
    volume holds; ToFrame's frame of one bin is the event frame; Denoise keeps a subset."""
    transforms = pytest.importorskip("tonic.transforms", reason="tonic is not installed (the tonic extra)")
    env = gym.make("ceril_jax/CartPole-v1", obs="event_frame", event_list=4096, resolution=(24, 32), substeps=3)
    env.reset(seed=1)
    for _ in range(4):
        frame, _, _, _, info = env.step(1)
    events = info["events"].to_tonic()
    assert int(info["events"].n_dropped) == 0 and len(events) == int(frame.sum()) > 0
    sensor = (32, 24, 2)  # tonic's (width, height, polarities)
    (tonic_frame,) = transforms.ToFrame(sensor_size=sensor, n_event_bins=1)(events)  # [2, H, W]: OFF, ON
    np.testing.assert_array_equal(tonic_frame[1], frame[..., 0])
    np.testing.assert_array_equal(tonic_frame[0], frame[..., 1])
    kept = transforms.Denoise(filter_time=10_000)(events)
    assert 0 < len(kept) <= len(events)


def test_single_envs_of_the_same_settings_share_one_compiled_step():
    """SB3's and gymnasium's vectors of single envs: one compile, not one per env."""
    a, b = (gym.make("ceril_jax/CartPole-v1", obs="state", crop=[0, 1, 0, 1]).unwrapped for _ in range(2))
    other = gym.make("ceril_jax/CartPole-v1", obs="state", substeps=2).unwrapped
    assert a._step is b._step and a._step is not other._step
    a.reset(seed=0)
    b.reset(seed=1)
    assert not np.array_equal(a.step(0)[0], b.step(0)[0])  # each its own state
