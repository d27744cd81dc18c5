"""The pure-JAX envs against gymnasium itself, plus sub-stepping, rendering and brax."""

import gymnasium as gym
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from ceril_jax import sim

GYM_IDS = {"cartpole": "CartPole-v1", "pendulum": "Pendulum-v1", "mountaincar": "MountainCar-v0"}
SEEDS = (0, 1, 2)


def random_action(name, rng, q):
    if name == "pendulum":
        return rng.uniform(-2.5, 2.5, size=(1,)).astype(np.float32)  # beyond the limit: clipping
    if name == "mountaincar" and rng.uniform() < 0.8:
        return int(2 if q[1] >= 0 else 0)  # pump energy so that some episodes reach the flag
    return int(rng.integers(0, 2 if name == "cartpole" else 3))


def gym_rollout(name, seed, max_len=600):
    """Steps gymnasium with random actions; records the internal state before each step."""
    env = gym.make(GYM_IDS[name])
    env.reset(seed=seed)
    rng = np.random.default_rng(seed)
    rec = {k: [] for k in ("q", "t", "action", "obs", "reward", "terminated", "truncated")}
    for t in range(max_len):
        q = np.array(env.unwrapped.state, dtype=np.float64)
        a = random_action(name, rng, q)
        obs, reward, terminated, truncated, _ = env.step(a)
        for k, v in zip(rec, (q, t, a, obs, reward, terminated, truncated)):
            rec[k].append(v)
        if terminated or truncated:
            break
    return {k: np.array(v) for k, v in rec.items()}


def _state_at(env, q, step_index):
    state = env.reset_to(q)
    ps = state.pipeline_state.replace(substep=jnp.int32(step_index * env.substeps))
    return state.replace(pipeline_state=ps)


@pytest.fixture(scope="module", params=sorted(GYM_IDS))
def env_and_rollouts(request):
    name = request.param
    env = sim.make(name, substeps=1, obs="state")
    return name, env, [gym_rollout(name, seed) for seed in SEEDS]


def test_parity_with_state_injected_each_step(env_and_rollouts):
    name, env, rollouts = env_and_rollouts
    cat = {k: np.concatenate([r[k] for r in rollouts]) for k in rollouts[0]}

    @jax.jit
    def one_step(q, t, a):
        return jax.vmap(lambda q, t, a: env.step(_state_at(env, q, t), a))(q, t, a)

    out = one_step(jnp.asarray(cat["q"], jnp.float32), jnp.asarray(cat["t"]), jnp.asarray(cat["action"]))
    np.testing.assert_allclose(out.obs, cat["obs"], atol=1e-5)
    np.testing.assert_allclose(out.info["physics"], cat["obs"], atol=1e-5)
    np.testing.assert_allclose(out.reward, cat["reward"], atol=1e-5)
    np.testing.assert_array_equal(out.info["terminated"], cat["terminated"])
    np.testing.assert_array_equal(out.info["truncated"], cat["truncated"])
    np.testing.assert_array_equal(out.done, cat["terminated"] | cat["truncated"])
    if name == "mountaincar":
        assert cat["terminated"].any(), "the pumping policy should reach the flag in some episode"


def test_parity_free_running(env_and_rollouts):
    name, env, rollouts = env_and_rollouts

    @jax.jit
    def run(q0, actions):
        def body(state, a):
            state = env.step(state, a)
            return state, (state.obs, state.reward, state.info["terminated"], state.info["truncated"])

        return jax.lax.scan(body, env.reset_to(q0), actions)[1]

    ended = []
    for r in rollouts:
        steps = min(len(r["t"]), 200)
        pad = np.zeros((200 - steps,) + r["action"].shape[1:], r["action"].dtype)
        obs, reward, term, trunc = run(
            jnp.asarray(r["q"][0], jnp.float32), jnp.asarray(np.concatenate([r["action"][:steps], pad]))
        )
        # float32 against gymnasium's float64: rounding grows along a free-running swing (to
        # ~2e-3 by step 170 of a Pendulum episode, depending on how XLA compiled it); a
        # wrong carry or reset would differ by O(1). Each step alone: the test above, at 1e-5.
        np.testing.assert_allclose(obs[:steps], r["obs"][:steps], atol=1e-2)
        np.testing.assert_allclose(reward[:steps], r["reward"][:steps], atol=1e-2)
        np.testing.assert_array_equal(term[:steps], r["terminated"][:steps])
        np.testing.assert_array_equal(trunc[:steps], r["truncated"][:steps])
        ended.append(bool(r["terminated"][:steps].any() or r["truncated"][:steps].any()))
    # Every env's episodes end within 200 steps here: by termination, or Pendulum's time limit.
    assert all(ended)


@pytest.mark.parametrize("name", sorted(GYM_IDS))
def test_truncation_boundary_in_simulated_time(name):
    env = sim.make(name, substeps=4, obs="state")
    q0 = {"cartpole": [0.0, 0.0, 0.0, 0.0], "pendulum": [3.0, 0.0], "mountaincar": [-0.5, 0.0]}[name]
    action = jnp.array([0.0]) if name == "pendulum" else 1 if name == "mountaincar" else 0
    step = jax.jit(env.step)
    # Two steps before gymnasium's limit; the first ends at limit - 1 steps, the second at it.
    state = step(_state_at(env, jnp.array(q0), env.max_steps - 2), action)
    assert not bool(state.info["truncated"]) and not bool(state.done)
    state = step(state, action)
    assert bool(state.info["truncated"]) and not bool(state.info["terminated"]) and bool(state.done)
    np.testing.assert_allclose(float(state.info["time"]), env.time_limit, rtol=1e-6)
    # Past the limit nothing is integrated any more.
    after = step(state, action)
    np.testing.assert_array_equal(after.pipeline_state.q, state.pipeline_state.q)
    assert not bool(np.any(after.info["frame_valid"]))


@pytest.fixture(scope="module")
def pixel_envs():
    return {name: sim.make(name, substeps=5, resolution=(24, 32)) for name in GYM_IDS}


def _n_substep_rollout(env, key, steps=8):
    @jax.jit
    def run(key):
        keys = jax.random.split(key, steps + 1)

        def body(state, k):
            if env.discrete:
                a = jax.random.randint(k, (), 0, env.num_actions)
            else:
                a = jax.random.uniform(k, (1,), minval=-2.0, maxval=2.0)
            state = env.step(state, a)
            return state, state

        return jax.lax.scan(body, env.reset(keys[0]), keys[1:])[1]

    return run(key)


@pytest.mark.parametrize("name", sorted(GYM_IDS))
def test_substeps_frames_rewards_and_timestamps(pixel_envs, name):
    env = pixel_envs[name]
    states = _n_substep_rollout(env, jax.random.PRNGKey(3))
    frames = np.asarray(states.obs)
    assert frames.shape == (8, 5, 24, 32) and frames.dtype == np.float32
    assert frames.min() >= 0.0 and frames.max() <= 1.0 and frames.std() > 0
    if name != "pendulum":  # constant densities: exactly the discrete reward
        discrete = {"cartpole": 1.0, "mountaincar": -1.0}[name]
        full = np.asarray(states.info["frame_valid"]).all(-1)
        np.testing.assert_allclose(np.asarray(states.reward)[full], discrete, rtol=1e-6)
    # Frame timestamps: one per sub-step, dt / N apart, ending at the state's time.
    dt = env.dt / 5
    expected = (np.arange(8)[:, None] * 5 + np.arange(1, 6)[None, :]) * dt
    valid = np.asarray(states.info["frame_valid"])
    np.testing.assert_allclose(np.asarray(states.info["frame_time"])[valid], expected[valid], rtol=1e-5)
    # Each frame is the rendering of the physics at that sub-step: check one directly.
    q_frame = np.asarray(states.info["frame_physics"])[2, 3]
    if name == "pendulum":
        q_frame = np.array([np.arctan2(q_frame[1], q_frame[0]), q_frame[2]])
    np.testing.assert_allclose(env.render(jnp.asarray(q_frame)), frames[2, 3], atol=1e-4)


def test_substep_pendulum_reward_is_the_density_integral(pixel_envs):
    """Five sub-steps of dt / 5 against a NumPy loop of gymnasium's equations."""
    five = pixel_envs["pendulum"]
    th, thdot, u, dt = 0.3, 0.5, 1.0, 0.05 / 5
    reward = 0.0
    for _ in range(5):
        reward -= (((th + np.pi) % (2 * np.pi) - np.pi) ** 2 + 0.1 * thdot**2 + 0.001 * u**2) * dt / 0.05
        thdot = np.clip(thdot + (3 * 10 / 2 * np.sin(th) + 3.0 * u) * dt, -8, 8)
        th = th + thdot * dt
    state = five.step(five.reset_to(jnp.array([0.3, 0.5])), jnp.array([u]))
    np.testing.assert_allclose(float(state.reward), reward, rtol=1e-5)
    np.testing.assert_allclose(state.pipeline_state.q, [th, thdot], rtol=1e-5)


def test_termination_mid_step_stops_integrating(pixel_envs):
    env = pixel_envs["cartpole"]
    state = env.step(env.reset_to(jnp.array([2.3995, 1.0, 0.0, 0.0])), 1)
    valid = np.asarray(state.info["frame_valid"])
    np.testing.assert_array_equal(valid, [True, False, False, False, False])
    assert bool(state.info["terminated"]) and not bool(state.info["truncated"])
    np.testing.assert_allclose(float(state.reward), 1.0 / 5)
    np.testing.assert_allclose(float(state.info["time"]), env.dt / 5, rtol=1e-6)
    frames = np.asarray(state.obs)
    for k in range(1, 5):
        np.testing.assert_array_equal(frames[k], frames[0])


@pytest.mark.parametrize("name,coords", [("cartpole", (0, 2)), ("pendulum", (0,)), ("mountaincar", (0,))])
def test_render_gradient_finite_and_nonzero(pixel_envs, name, coords):
    env = pixel_envs[name]
    h, w = env.viewport.height, env.viewport.width
    weights = jnp.linspace(0.0, 1.0, h * w).reshape(h, w)  # a fixed image to project onto
    q = {"cartpole": [0.3, 0.0, 0.1, 0.0], "pendulum": [0.6, 0.0], "mountaincar": [-0.5, 0.0]}[name]
    grad_weighted = jax.grad(lambda q: jnp.sum(env.render(q) * weights))(jnp.array(q))
    grad_sum = jax.grad(lambda q: jnp.sum(env.render(q)))(jnp.array(q))
    assert np.all(np.isfinite(grad_weighted)) and np.all(np.isfinite(grad_sum))
    for c in coords:
        assert abs(float(grad_weighted[c])) > 1e-3, (name, c, grad_weighted)
    assert np.any(np.abs(grad_sum) > 1e-3), (name, grad_sum)


def test_render_matches_gymnasium_geometry():
    """Our frames against gymnasium's own renderer, box-downsampled to the same size."""
    from PIL import Image

    for name, q in (("cartpole", [0.8, 0.0, 0.15, 0.0]), ("pendulum", [0.7, 0.0]), ("mountaincar", [-0.5, 0.0])):
        env = sim.make(name, resolution=(40, 60) if name != "pendulum" else (50, 50))
        ours = np.asarray(env.render(jnp.array(q)))
        g = gym.make(GYM_IDS[name], render_mode="rgb_array")
        g.reset(seed=0)
        g.unwrapped.state = np.array(q)
        ref = np.asarray(Image.fromarray(g.render()).convert("L").resize(ours.shape[::-1], Image.BOX)) / 255.0
        g.close()
        # Same shapes at the same places: the darkest pixels (cart, rod, car) coincide.
        dark_ours, dark_ref = ours < 0.5, ref < 0.5
        overlap = (dark_ours & dark_ref).sum() / max(dark_ref.sum(), 1)
        assert overlap > 0.6, (name, overlap)
        # Lines (track, hill) are drawn at least one output pixel wide, darker than
        # gymnasium's one-screen-pixel lines averaged down: a small mean difference remains.
        assert np.abs(ours - ref).mean() < 0.05, name


def test_rgb_frames_are_the_colour_version_of_grey():
    grey = sim.make("cartpole", substeps=2, resolution=(24, 32))
    rgb = sim.make("cartpole", substeps=2, resolution=(24, 32), rgb=True)
    q = jnp.array([0.5, 0.0, -0.1, 0.0])
    frames = np.asarray(rgb.step(rgb.reset_to(q), 0).obs)
    assert frames.shape == (2, 24, 32, 3)
    luma = frames @ np.array([0.299, 0.587, 0.114], np.float32)
    np.testing.assert_allclose(luma, grey.step(grey.reset_to(q), 0).obs, atol=1e-5)
    assert np.abs(frames[..., 0] - frames[..., 2]).max() > 0.1  # the pole is coloured


def test_brax_training_wrappers_run_over_state_env():
    from brax.envs.wrappers.training import wrap

    env = wrap(sim.make("cartpole", substeps=2, obs="state"), episode_length=30)
    state = jax.jit(env.reset)(jax.random.split(jax.random.PRNGKey(0), 6))
    step = jax.jit(env.step)
    saw_done = np.zeros(6, bool)
    for t in range(40):
        state = step(state, jnp.full((6,), t % 2))
        done = np.asarray(state.done) > 0
        saw_done |= done
        # Auto-reset: an env that ended starts over from its first state and clock.
        np.testing.assert_array_equal(np.asarray(state.pipeline_state.substep)[done], 0)
    assert state.obs.shape == (6, 4) and saw_done.all()


def test_params_are_a_vmappable_pytree():
    env = sim.make("pendulum", substeps=1, obs="state")
    params = jax.vmap(lambda g: sim.PendulumParams(g=g))(jnp.array([5.0, 10.0, 20.0]))
    step = jax.vmap(lambda p: env.step(env.reset_to(jnp.array([1.0, 0.0]), p), jnp.array([0.0]), p))
    thdot = np.asarray(step(params).pipeline_state.q[:, 1])
    np.testing.assert_allclose(thdot, 1.5 * np.array([5.0, 10.0, 20.0]) * np.sin(1.0) * 0.05, rtol=1e-5)


@pytest.mark.parametrize(
    "args,options,match",
    [
        (("cartpole",), {"substeps": 0}, "substeps"),
        (("cartpole",), {"substeps": 2.5}, "substeps"),
        (("pendulum",), {"resolution": -4}, "resolution"),
        (("pendulum",), {"resolution": (64, 0)}, "resolution"),
        (("mountaincar",), {"obs": "rgb"}, "obs"),
        (("mountaincar",), {"crop": (0.5, 0.2, 0, 1)}, "crop"),
        (("cartpole",), {"colour": True}, "colour"),
        (("acrobot",), {}, "cartpole"),
    ],
)
def test_invalid_options_raise_before_compiling(args, options, match, monkeypatch):
    def no_compile(*a, **k):
        raise AssertionError("compiled before validating")

    monkeypatch.setattr(jax, "jit", no_compile)
    with pytest.raises(ValueError, match=match) as err:
        sim.make(*args, **options)
    assert "allowed" in str(err.value)


@pytest.mark.parametrize("name", ["cartpole", "pendulum", "mountaincar"])
def test_q_from_physics_inverts_physics_vector(name):
    """Frames re-rendered from mu (evaluation videos) show the state mu came from."""
    env = sim.make(name)
    qs = jax.vmap(lambda k: env.sample_initial(k, env.params))(jax.random.split(jax.random.PRNGKey(3), 16))
    if name == "pendulum":  # any angle in (-pi, pi], any speed
        qs = jnp.stack([jnp.linspace(-3.1, 3.1, 16), jnp.linspace(-8.0, 8.0, 16)], axis=-1)
    back = env.q_from_physics(jax.vmap(env.physics_vector)(qs))
    np.testing.assert_allclose(np.asarray(back), np.asarray(qs), atol=1e-5)
    np.testing.assert_allclose(np.asarray(jax.vmap(env.render)(back)), np.asarray(jax.vmap(env.render)(qs)), atol=1e-5)


@pytest.mark.parametrize(
    "name, target, index, rate", [("cartpole", "cart", 1, 25.0), ("pendulum", "", 1, 5.0), ("mountaincar", "", 1, 0.1)]
)
def test_disturbances_reproduce_by_seed_and_kick_only_their_target(name, target, index, rate):
    """One sub-step per step: the disturbed env's trajectory is the undisturbed env's,
    stepped from each state with the recorded impulse added to the target component at
    the sub-step it names; the impulses are +-magnitude, repeat with the seed and differ
    with another; their count over many episodes is the Poisson rate's."""
    magnitude, steps = 0.3 if name != "mountaincar" else 0.01, 150
    disturbed = sim.make(name, substeps=1, obs="state", disturbance=sim.Disturbance(rate, magnitude, target))
    plain = sim.make(name, substeps=1, obs="state")
    action = jnp.array([0.5]) if name == "pendulum" else 1

    @jax.jit
    def run(key):
        def body(state, _):
            state = disturbed.step(state, action)
            return state, (state.info["frame_impulse"][0], state.info["physics"], state.pipeline_state.q)

        first = disturbed.reset(key)
        return first.pipeline_state.q, jax.lax.scan(body, first, None, length=steps)[1]

    q0, (impulses, physics, qs) = run(jax.random.PRNGKey(1))
    sizes = np.unique(np.asarray(impulses, np.float64))
    np.testing.assert_allclose(np.abs(sizes[sizes != 0]), magnitude, rtol=1e-6)
    assert np.any(impulses != 0)
    np.testing.assert_array_equal(run(jax.random.PRNGKey(1))[1][0], impulses)
    assert not np.array_equal(run(jax.random.PRNGKey(2))[1][0], impulses)
    # The reference: the plain env, one step at a time from the previous state, kicked by hand.
    step = jax.jit(lambda q, t: plain.step(_state_at(plain, q, t), action))
    q, alive = np.asarray(q0), True
    for t in range(steps):
        kicked = q.copy()
        kicked[index] += float(impulses[t])
        out = step(jnp.asarray(kicked), t)
        if not alive:
            break
        np.testing.assert_allclose(np.asarray(qs[t]), np.asarray(out.pipeline_state.q), atol=1e-5)
        q, alive = np.asarray(qs[t]), not bool(out.done)
    # Poisson counts: rate x simulated time over the sub-steps lived (Pendulum never ends early).
    if name == "pendulum":
        counts = [int(np.count_nonzero(run(jax.random.PRNGKey(k))[1][0])) for k in range(30)]
        expected = rate * steps * disturbed.substep_dt
        assert abs(np.mean(counts) - expected) < 3 * np.sqrt(expected / 30)


def test_an_env_without_disturbance_is_unchanged():
    """A Disturbance at rate 0 or magnitude 0 is no disturbance: the same states, and no
    extra info, as the env built without one."""
    plain = sim.make("pendulum", substeps=3, obs="state")
    for off in (sim.Disturbance(0.0, 1.0), sim.Disturbance(2.0, 0.0)):
        env = sim.make("pendulum", substeps=3, obs="state", disturbance=off)
        a, b = env.reset(jax.random.PRNGKey(0)), plain.reset(jax.random.PRNGKey(0))
        for _ in range(5):
            a, b = env.step(a, jnp.array([1.0])), plain.step(b, jnp.array([1.0]))
        assert sorted(a.info) == sorted(b.info)
        np.testing.assert_array_equal(a.obs, b.obs)


@pytest.mark.parametrize(
    "disturbance, named",
    [
        (sim.Disturbance(-1.0, 1.0), "disturbance.rate=-1.0"),
        (sim.Disturbance(1.0, float("nan")), "disturbance.magnitude=nan"),
        (sim.Disturbance(1.0, 1.0, "pole"), "disturbance.target='pole'"),
    ],
)
def test_a_bad_disturbance_is_a_named_error(disturbance, named):
    with pytest.raises(ValueError) as error:
        sim.make("pendulum", disturbance=disturbance)
    assert named in str(error.value)
