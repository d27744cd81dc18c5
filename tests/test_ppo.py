"""Continuous-time GAE against NumPy loops, and the trainer's data alignment."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from ceril_jax import config as C
from ceril_jax.ppo.gae import continuous_gae, decision_substeps, interval_reward
from ceril_jax.ppo.trainer import count_substeps

from tiny import TINY


def numpy_continuous_gae(rewards, values, next_values, deltas, terminated, done, gamma, lam):
    T, E = rewards.shape
    adv = np.zeros((T, E))
    for e in range(E):
        running = 0.0
        for t in reversed(range(T)):
            bootstrap = 0.0 if terminated[t, e] else gamma ** deltas[t, e] * next_values[t, e]
            td = rewards[t, e] + bootstrap - values[t, e]
            if done[t, e]:
                running = 0.0
            running = td + (gamma * lam) ** deltas[t, e] * running
            adv[t, e] = running
    return adv, adv + values


def cleanrl_gae(rewards, values, last_value, dones, gamma, lam):
    """CleanRL's discrete GAE: dones[t] means the episode ended at step t (no truncation)."""
    T = len(rewards)
    adv = np.zeros_like(rewards)
    last = 0.0
    for t in reversed(range(T)):
        next_value = last_value if t == T - 1 else values[t + 1]
        nonterminal = 1.0 - dones[t]
        delta = rewards[t] + gamma * next_value * nonterminal - values[t]
        last = delta + gamma * lam * nonterminal * last
        adv[t] = last
    return adv


def test_continuous_gae_matches_numpy_on_irregular_intervals():
    rng = np.random.default_rng(0)
    T, E = 40, 3
    rewards, values, next_values = rng.normal(size=(T, E)), rng.normal(size=(T, E)), rng.normal(size=(T, E))
    deltas = rng.integers(1, 9, size=(T, E)) / 4.0  # irregular: 0.25 .. 2 env steps
    terminated = rng.uniform(size=(T, E)) < 0.06
    truncated = ~terminated & (rng.uniform(size=(T, E)) < 0.06)
    done = terminated | truncated
    assert terminated.any() and truncated.any()
    ours = continuous_gae(
        *(jnp.asarray(a, jnp.float32) for a in (rewards, values, next_values, deltas, terminated, done)), 0.97, 0.9
    )
    ref = numpy_continuous_gae(rewards, values, next_values, deltas, terminated, done, 0.97, 0.9)
    np.testing.assert_allclose(ours[0], ref[0], atol=1e-4)
    np.testing.assert_allclose(ours[1], ref[1], atol=1e-4)


def test_env_step_counter_is_exact_after_ten_million_irregular_intervals():
    """The trainer's counter (`count_substeps`, as the update calls it) adds each
    decision's sub-steps as integers and divides by N only to report: after 10^7
    intervals of 1..5 of N = 5 sub-steps (early terminations among them) it equals
    NumPy's integer count, and the env steps equal the exact fraction. The float32 sum of the intervals (the counter
    before) is off by more than an env step."""
    n, updates, decisions = 5, 10_000, 1_000
    rng = np.random.default_rng(0)
    held = rng.integers(1, n + 1, (updates, decisions))
    valid = np.arange(n) < held[..., None]  # [updates, decisions, N]: the first k sub-steps

    def update(counter, valid):  # one rollout of the trainer's counter
        return count_substeps(counter, decision_substeps(valid)[None]), None

    counter = jax.jit(lambda v: jax.lax.scan(update, jnp.int32(0), v)[0])(valid)
    exact = int(held.sum())
    assert int(counter) == exact and int(counter) / n == exact / n
    drifted = np.float32(0)
    for row in (held / n).astype(np.float32):
        drifted = np.float32(drifted + row.sum(dtype=np.float32))
    assert abs(float(drifted) - exact / n) > 1


def test_continuous_gae_reduces_to_standard_gae_with_unit_intervals():
    rng = np.random.default_rng(1)
    T = 50
    rewards, values = rng.normal(size=T), rng.normal(size=T)
    dones = (rng.uniform(size=T) < 0.1).astype(float)
    last_value = 0.7
    next_values = np.append(values[1:], last_value)  # terminations never bootstrap
    ours, _ = continuous_gae(
        jnp.asarray(rewards)[:, None],
        jnp.asarray(values)[:, None],
        jnp.asarray(next_values)[:, None],
        jnp.ones((T, 1)),
        jnp.asarray(dones)[:, None],
        jnp.asarray(dones)[:, None],
        0.99,
        0.95,
    )
    np.testing.assert_allclose(
        np.asarray(ours)[:, 0], cleanrl_gae(rewards, values, last_value, dones, 0.99, 0.95), atol=1e-4
    )


def test_interval_reward_integrates_with_continuous_discount():
    r = np.array([[0.2, 0.2, 0.2, 0.2, 0.2], [1.0, -1.0, 0.5, 0.0, 2.0]], np.float32)
    valid = np.array([[True] * 5, [True, True, True, False, False]])
    reward, delta = interval_reward(jnp.asarray(r), jnp.asarray(valid), 5, 0.9)
    expected = [sum(0.9 ** (j / 5) * r[0, j] for j in range(5)), sum(0.9 ** (j / 5) * r[1, j] for j in range(3))]
    np.testing.assert_allclose(reward, expected, rtol=1e-6)
    np.testing.assert_allclose(delta, [1.0, 0.6], rtol=1e-6)


def decisions(x):
    """A rollout's [T, E, ...] as [T * E, ...]."""
    return x.reshape((-1,) + x.shape[2:])


def numpy_head(x, heads, name: str, layers: int):
    """The tanh MLP `name` (actor, critic) of a model's head parameters, in NumPy."""
    x = np.asarray(x, np.float64)
    for i in range(layers):
        x = np.tanh(x @ heads[f"{name}_{i}"]["kernel"] + heads[f"{name}_{i}"]["bias"])
    return x @ heads[f"{name}_out"]["kernel"] + heads[f"{name}_out"]["bias"]


def tiny(**overrides):
    """The tests' small CartPole run (tests/tiny.py), two updates a chunk, as a config."""
    args = TINY + ["updates_per_chunk=2"] + [f"{k}={v}" for k, v in overrides.items()]
    return C.parse(args)


@pytest.mark.parametrize("env", ["pendulum", "cartpole"])
def test_rollout_bootstraps_from_the_right_values(env):
    """The trainer's advantages against the NumPy loop fed with independently wired
    values: after a truncation (Pendulum's 200-step limit, inside this rollout) the value
    of the episode's final observation, stepped here by gymnasium from the recorded state
    and action (not the reset state's, which the trainer's next decision sees); after a
    termination (CartPole's falls) no bootstrap; after the rollout's last decision the
    value of the state it left."""
    import gymnasium as gym

    from ceril_jax.ppo.trainer import make_train

    T, E = (205, 2) if env == "pendulum" else (64, 4)
    cfg = tiny(
        env=env,
        model="state",
        **{"sim.substeps": 1, "ppo.num_envs": E, "ppo.num_steps": T, "ppo.minibatch_size": E * T},
        **{"ppo.normalize_obs": False, "ppo.normalize_reward": False, "ppo.gamma": 0.9, "ppo.gae_lambda": 0.8},
    )
    trainer = make_train(cfg)
    after, traj = jax.jit(trainer.rollout)(trainer.init(jax.random.PRNGKey(0)))
    advantages, _ = jax.jit(trainer.targets)(after, traj)
    params, agent = after.params, trainer.model.module
    value = lambda obs: np.asarray(
        agent.apply(
            params,
            jnp.asarray(obs, jnp.float32),
            trainer.model.initial_carry(len(obs)),
            jnp.zeros(len(obs), bool),
            jnp.ones((len(obs), 1), bool),
        ).value
    )
    tr = jax.tree.map(np.asarray, traj)
    truncated = (tr.done > 0) & (tr.terminated == 0)
    assert truncated.any() == (env == "pendulum") and (tr.terminated > 0).any() == (env == "cartpole")
    nxt = np.concatenate([tr.value[1:], value(np.asarray(after.env_state.obs))[None]])
    gym_env = gym.make("Pendulum-v1").unwrapped
    gym_env.reset(seed=0)
    for t, e in zip(*np.nonzero(truncated)):
        cos, sin, thdot = tr.physics[t, e]
        gym_env.state = np.array([np.arctan2(sin, cos), thdot], np.float64)
        final_obs, *_ = gym_env.step(tr.action[t, e].reshape(1).astype(np.float64))
        nxt[t, e] = value(final_obs[None])[0]
        assert abs(nxt[t, e] - tr.value[(t + 1) % T, e]) > 1e-3  # the reset state's value differs
    nxt[tr.terminated > 0] = np.nan  # never read
    want, _ = numpy_continuous_gae(tr.reward, tr.value, nxt, tr.delta, tr.terminated, tr.done, 0.9, 0.8)
    np.testing.assert_allclose(np.asarray(advantages), want, rtol=1e-4, atol=1e-4)


def test_observation_transform_is_what_the_model_sees():
    """`observation_transform` (experiments/noisy_state.py's noise) changes the model's
    input in the rollout and in evaluation, and nothing else: CartPole's state input is
    mu, so the rollout's observations are the recorded physics transformed."""
    from ceril_jax.ppo.trainer import make_train

    shift = jnp.array([1.0, -2.0, 3.0, 0.5])
    trainer = make_train(tiny(model="state"), observation_transform=lambda obs: 2.0 * obs + shift)
    _, traj = jax.jit(trainer.rollout)(trainer.init(jax.random.PRNGKey(0)))
    np.testing.assert_allclose(np.asarray(traj.obs), 2.0 * np.asarray(traj.physics) + np.asarray(shift), rtol=1e-6)
    state = trainer.eval_env.reset(jax.random.PRNGKey(1))
    np.testing.assert_allclose(
        np.asarray(trainer.eval_env.view(state.obs)), 2.0 * np.asarray(state.info["physics"]) + np.asarray(shift)
    )


def test_projection_target_is_per_env_and_time_aligned():
    """The stored target mu of each decision is the state the model saw: drawing it gives
    the observed frame (model=naturecnn reads the latest RGB frame), env by env."""
    from ceril_jax.ppo.trainer import make_train

    trainer = make_train(tiny(model="naturecnn", **{"ppo.num_steps": 60}))
    runner = trainer.init(jax.random.PRNGKey(0))
    _, traj = jax.jit(trainer.rollout)(runner)
    base = trainer.env.base
    drawn = jax.vmap(jax.vmap(lambda mu: base.render(base.q_from_physics(mu))))(traj.physics)
    np.testing.assert_allclose(np.asarray(drawn), np.asarray(traj.obs), atol=1e-5)
    # a target one decision late would draw the next frame instead
    assert np.abs(np.asarray(drawn[1:]) - np.asarray(traj.obs[:-1])).max() > 0.1
    assert np.abs(np.asarray(traj.physics[:, 0] - traj.physics[:, 1])).max() > 0  # not broadcast
    assert np.asarray(traj.done).sum() > 0  # covers episodes that ended and reset


def test_event_triggered_intervals_end_once_enough_events_arrived():
    from ceril_jax.ppo.trainer import make_train

    K = 8
    cfg = tiny(
        model="ceril", **{"sim.substeps": 4, "control.mode": "events", "control.min_events": K, "ppo.num_steps": 12}
    )
    trainer = make_train(cfg)
    _, traj = jax.jit(trainer.rollout)(trainer.init(jax.random.PRNGKey(0)))
    held = np.round(np.asarray(traj.delta) * 4).astype(int)  # sub-steps each decision held
    ended = np.asarray(traj.done) > 0
    events = np.asarray(traj.events)
    early = (held < 4) & ~ended
    assert early.any() and (held == 4).any()  # both kinds of interval occur
    assert np.all(events[early] >= K)  # an interval cut short had its K events
    # The next decision's observation has exactly the bins of the interval just held.
    following = np.asarray(traj.valid).sum(-1)[1:]
    keep = ~ended[:-1]
    np.testing.assert_array_equal(following[keep], held[:-1][keep])


@pytest.mark.parametrize(
    "control,expected",
    [({}, 501), ({"control.max_substeps": 1}, 1001), ({"control.mode": "random", "control.min_substeps": 1}, 1001)],
)
def test_evaluation_covers_the_longest_episode(control, expected):
    """CartPole's 500 steps at N = 2: one decision a step, or two when a decision holds
    one sub-step (fixed at max_substeps=1, or random down to min_substeps=1)."""
    from ceril_jax.ppo.trainer import episode_decisions

    assert episode_decisions(tiny(**control), 500) == expected


@pytest.mark.parametrize("deterministic", [True, False])
def test_evaluation_acts_greedily_unless_told_to_sample(deterministic):
    """`eval_deterministic` picks each env's most likely action (NumPy argmax of the
    logits); `false` samples, so near the start, where the policy is near uniform, many
    of 256 envs act otherwise."""
    from ceril_jax.ppo.trainer import make_policy, make_train

    trainer = make_train(tiny(model="state", eval_deterministic=deterministic))
    params, n = trainer.init(jax.random.PRNGKey(0)).policy_params, 256
    state = jax.vmap(trainer.eval_env.reset)(jax.random.split(jax.random.PRNGKey(1), n))
    policy = jax.jit(make_policy(trainer.setup, params, deterministic))  # observations to actions, no env
    action, out = policy(
        state.obs, state.info["frame_valid"], trainer.model.initial_carry(n), jnp.ones(n, bool), jax.random.PRNGKey(2)
    )
    argmax = np.argmax(np.asarray(out.policy.logits), axis=-1)
    differs = np.mean(np.asarray(action) != argmax)
    if deterministic:
        assert differs == 0
    else:
        assert 0.2 < differs < 0.8


def _same_arrays(a, b) -> bool:
    """Two pytrees hold equal arrays, leaf for leaf."""
    return all(np.array_equal(x, y) for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b)))


def test_warmup_trains_only_the_encoder_first():
    """With ppo.warmup_updates=1 the first update leaves the heads (and their Adam state)
    at init while the encoder learns; the second update trains the heads too."""
    from ceril_jax.ppo.trainer import make_train, split_params

    overrides = {"net.detach_encoder": True, "ppo.warmup_updates": 1}  # ceril's split, a cheaper compile
    trainer = make_train(tiny(model="naturecnn_e", updates_per_chunk=1, **overrides))
    runner = trainer.init(jax.random.PRNGKey(0))
    first, _ = trainer.train_chunk(runner)
    second, _ = trainer.train_chunk(first)
    (h0, b0), (h1, b1), (h2, _) = (split_params(r.params) for r in (runner, first, second))
    same = _same_arrays
    assert same(h0, h1) and same(runner.opt_state[0], first.opt_state[0])
    assert not same(b0, b1)
    assert not same(h1, h2)


def test_sequence_projection_loss_matches_single_decisions():
    """At the rollout's own parameters, the projection loss on sequences of K decisions
    (the carry recomputed through them, episodes starting inside) equals the loss on the
    decisions one by one from their stored carries: the sequences keep each decision's
    observation, carry, reset and target together."""
    from ceril_jax.ppo.trainer import make_train

    steps = {"model": "ceril", "ppo.num_steps": 60, "ppo.minibatch_size": 40}
    single = make_train(tiny(**steps))
    runner = single.init(jax.random.PRNGKey(0))
    _, traj = jax.jit(single.rollout)(runner)
    assert np.asarray(traj.reset)[1:][np.arange(1, 60) % 4 != 0].any()  # an episode starts inside a sequence
    want = single.projection_loss(runner.params, runner.normalizer, traj)
    # The rollout keeps the event counts as small unsigned integers (uint16 at the CartPole
    # preset's C = 0.02, whose counts can pass 255): the encoder reads the same numbers.
    assert traj.obs.dtype in (jnp.uint8, jnp.uint16) and float(traj.obs.max()) > 1
    as_float = single.projection_loss(runner.params, {}, traj._replace(obs=traj.obs.astype(jnp.float32)))
    np.testing.assert_array_equal(as_float, want)
    got = make_train(tiny(**steps, **{"ppo.proj_sequence": 4})).projection_loss(runner.params, {}, traj)
    np.testing.assert_allclose(got, want, rtol=1e-5)
    shifted = traj._replace(physics=jnp.roll(traj.physics, 1, axis=0))
    assert abs(float(single.projection_loss(runner.params, {}, shifted)) - float(want)) > 1e-3


def test_encoder_lr_and_proj_fraction_move_only_the_body():
    """ppo.encoder_lr is the body's own learning rate, and ppo.proj_fraction the share of
    the rollout its projection epoch steps on: with a detached encoder the heads' update
    is unchanged by either, and the body's differs (half the rollout: one Adam step of
    the body instead of two)."""
    import optax

    from ceril_jax.ppo.trainer import make_train, split_params

    runs, body_steps = [], []
    for extra in ({}, {"ppo.encoder_lr": 1e-2}, {"ppo.proj_fraction": 0.5}):
        # NatureCNN-e detached: the same split as ceril, a cheaper compile
        trainer = make_train(tiny(model="naturecnn_e", updates_per_chunk=1, **{"net.detach_encoder": True, **extra}))
        runner = trainer.train_chunk(trainer.init(jax.random.PRNGKey(0)))[0]
        runs.append(split_params(runner.params))
        body_steps.append(int(optax.tree_utils.tree_get(runner.opt_state[1], "count")))
    (heads, body), *others = runs
    for other_heads, other_body in others:
        assert all(np.array_equal(x, y) for x, y in zip(jax.tree.leaves(heads), jax.tree.leaves(other_heads)))
        assert not all(np.allclose(x, y) for x, y in zip(jax.tree.leaves(body), jax.tree.leaves(other_body)))
    assert body_steps == [2, 2, 1]  # TINY: 32 decisions in minibatches of 16


def test_heads_train_on_the_cached_projection():
    """net.head_input=projection: the rollout caches, per decision, the projection of its
    own observation and carry (what the heads' epochs then train on), with head_stack=2
    after the previous decision's in the same env (its own at an episode's start), and
    one update moves the heads."""
    from ceril_jax.ppo.trainer import make_train, split_params

    trainer = make_train(
        tiny(model="ceril", updates_per_chunk=1, **{"net.head_input": "projection", "net.head_stack": 2})
    )
    runner = trainer.init(jax.random.PRNGKey(0))
    rollout, flat = jax.jit(trainer.rollout), lambda x: x.reshape((-1,) + x.shape[2:])
    apply = jax.jit(trainer.model.module.apply)
    cached, projection, reset, later = [], [], [], runner
    for _ in range(6):  # consecutive rollouts: the history carries across them, and episodes restart
        later, traj = rollout(later)
        out = apply(runner.params, flat(traj.obs), jax.tree.map(flat, traj.carry), flat(traj.reset), flat(traj.valid))
        cached.append(traj.head_input)
        projection.append(np.asarray(out.projection).reshape(traj.head_input.shape[:2] + (4,)))  # CartPole's mu
        reset.append(np.asarray(traj.reset)[..., None])
    cached, projection, reset = (np.concatenate(x) for x in (cached, projection, reset))
    assert reset[0].all() and reset[1:].any()  # decision 0 starts every episode; some restart later
    previous = np.concatenate([projection[:1], projection[:-1]])
    expected = np.concatenate([np.where(reset, projection, previous), projection], axis=-1)
    np.testing.assert_allclose(cached, expected, atol=1e-5)
    after, _ = trainer.train_chunk(runner)
    heads_before, heads_after = split_params(runner.params)[0], split_params(after.params)[0]
    assert any(not np.array_equal(a, b) for a, b in zip(jax.tree.leaves(heads_before), jax.tree.leaves(heads_after)))


def test_an_asymmetric_critic_reads_the_true_state():
    """net.critic_input=state: the rollout's values and the bootstrap after its last
    decision are the critic's MLP, in NumPy, of the env's true state mu (the advantages
    against the NumPy loop fed with them), while the policy reads the projection; the
    heads' epochs, from the cached inputs, see the rollout's values and log-probs."""
    from ceril_jax.ppo import losses
    from ceril_jax.ppo.trainer import make_train, split_params

    overrides = {"net.head_input": "projection", "net.critic_input": "state"}
    plain = {"ppo.normalize_targets": False, "ppo.normalize_reward": False, "ppo.num_steps": 32}
    cfg = tiny(model="ceril", **overrides, **plain)
    trainer = make_train(cfg)
    runner = trainer.init(jax.random.PRNGKey(0))
    after, traj = jax.jit(trainer.rollout)(runner)
    advantages, returns = jax.jit(trainer.targets)(after, traj)
    heads = jax.tree.map(np.asarray, split_params(runner.params)[0])

    def critic(mu):
        return numpy_head(mu, heads, "critic", len(cfg.net.hidden))[..., 0]

    tr = jax.tree.map(np.asarray, traj)
    np.testing.assert_array_equal(tr.critic_state, tr.physics)
    np.testing.assert_allclose(tr.value, critic(tr.physics), rtol=1e-5, atol=1e-5)
    assert (tr.terminated > 0).any()  # CartPole's falls: no bootstrap there
    nxt = np.concatenate([tr.value[1:], critic(after.env_state.info["physics"])[None]])
    nxt[tr.terminated > 0] = np.nan  # never read
    p = cfg.ppo
    want, _ = numpy_continuous_gae(tr.reward, tr.value, nxt, tr.delta, tr.terminated, tr.done, p.gamma, p.gae_lambda)
    np.testing.assert_allclose(np.asarray(advantages), want, rtol=1e-4, atol=1e-4)
    # The heads' loss on the rollout: the values it reads are the rollout's (value loss
    # against its returns in NumPy), and so are the log-probs (approximate KL 0).
    flat = jax.tree.map(decisions, (traj, advantages, returns))
    _, metrics = losses.heads_loss(trainer.model.module, p, split_params(runner.params)[0], *flat)
    err = tr.value - np.asarray(returns)
    want_loss = np.mean(np.abs(err)) if p.value_loss == "l1" else 0.5 * np.mean(err**2)
    np.testing.assert_allclose(float(metrics["value_loss"]), want_loss, rtol=1e-4)
    assert abs(float(metrics["approx_kl"])) < 1e-6


def test_a_teacher_labels_each_decision_and_its_kl_enters_the_actors_loss(tmp_path):
    """teacher=: the rollout stores, at each decision, the teacher's action distribution
    at the true state mu (its actor in NumPy, from its saved parameters and input
    statistics); the heads' loss adds ppo.teacher_coef times the mean KL(teacher ||
    actor), summed in NumPy from the two actors' logits. A bad teacher is a named error
    before anything is written, for one run and for seeds in one program."""
    from ceril_jax.evaluate import load_run
    from ceril_jax.ppo import losses
    from ceril_jax.ppo import normalize as running
    from ceril_jax.ppo.trainer import make_train, split_params
    from ceril_jax.train import load_config, main, seed_configs

    teacher = tmp_path / "teacher"
    args = [*TINY, "model=state", "ppo.normalize_obs=true", "total_steps=64", "eval_points=1", f"out={teacher}"]
    assert main(args) == 0
    events = tmp_path / "events"  # the teacher's config as a model that reads events
    events.mkdir()
    saved = (teacher / "config.yaml").read_text()
    (events / "config.yaml").write_text(
        saved.replace("model: state", "model: ceril").replace("_obs: true", "_obs: false")
    )
    for folder, why in ((tmp_path, "no run folder"), (events, "model=ceril run")):
        for start in (load_config, seed_configs):  # one run, and seeds in one program
            with pytest.raises(ValueError, match=f"teacher=.*{why}"):
                start([*TINY, "seeds=10,11", f"teacher={folder}", f"out={tmp_path / 'never'}"])
    assert not (tmp_path / "never").exists()
    cfg = tiny(model="ceril", **{"net.head_input": "projection", "teacher": teacher, "ppo.teacher_coef": 2.0})
    trainer = make_train(cfg)
    runner = trainer.init(jax.random.PRNGKey(0))
    _, traj = jax.jit(trainer.rollout)(runner)
    _, saved = load_run(teacher)
    weights = jax.tree.map(np.asarray, split_params(saved.params)[0])
    stats = jax.tree.map(np.asarray, saved.normalizer[running.OBSERVATIONS])

    mu = np.asarray(traj.physics, np.float64)
    mu = np.clip((mu - stats["mean"]) / np.sqrt(stats["var"] + 1e-8), -10, 10)
    want = numpy_head(mu, weights, "actor", len(cfg.net.hidden))
    np.testing.assert_allclose(np.asarray(traj.teacher.logits), want, rtol=1e-4, atol=1e-5)

    flat = jax.tree.map(decisions, (traj, *jax.jit(trainer.targets)(runner, traj)))
    heads = split_params(runner.params)[0]
    far = {**heads["actor_out"], "kernel": heads["actor_out"]["kernel"] * 300.0}
    heads = {**heads, "actor_out": far}  # an actor far from the near-uniform teacher
    loss, metrics = losses.heads_loss(trainer.model.module, cfg.ppo, heads, *flat)
    student = numpy_head(flat[0].head_input, jax.tree.map(np.asarray, heads), "actor", len(cfg.net.hidden))
    log_p, log_q = (x - np.log(np.exp(x).sum(-1, keepdims=True)) for x in (want.reshape(student.shape), student))
    kl = np.mean(np.sum(np.exp(log_p) * (log_p - log_q), -1))
    np.testing.assert_allclose(float(metrics["teacher_kl"]), kl, rtol=1e-4)
    without, _ = losses.heads_loss(trainer.model.module, dataclasses.replace(cfg.ppo, teacher_coef=0.0), heads, *flat)
    np.testing.assert_allclose(float(loss - without), 2.0 * kl, rtol=1e-4)


def numpy_stats(stream, prior=1e-4):
    """Mean and variance of a stream [n, D] with a prior sample (mean 0, variance 1) of weight `prior`."""
    mean = stream.sum(0) / (len(stream) + prior)
    var = (prior * (1.0 + mean**2) + ((stream - mean) ** 2).sum(0)) / (len(stream) + prior)
    return mean, var


def test_running_stats_match_numpy_over_the_stream():
    """Batches merged one by one give NumPy's mean and variance of the whole stream with
    the prior (mean 0, variance 1) weighted as 1e-4 of a sample, and normalising uses
    them with SB3's clip."""
    from ceril_jax.ppo import normalize as N

    rng = np.random.default_rng(0)
    batches = [rng.normal(loc=[3.0, -0.02], scale=[2.0, 0.01], size=(n, 2)) for n in (1, 7, 64, 5)]
    stats = N.init_stats(2)
    for b in batches:
        stats = N.update_stats(stats, jnp.asarray(b, jnp.float32))
    stream, prior = np.concatenate(batches), 1e-4
    mean, var = numpy_stats(stream)
    np.testing.assert_allclose(stats["mean"], mean, rtol=1e-5, atol=1e-7)
    np.testing.assert_allclose(stats["var"], var, rtol=1e-4)
    np.testing.assert_allclose(float(stats["count"]), len(stream) + prior, rtol=1e-6)
    x = np.array([[3.0, 1.0]], np.float32)  # the second component 100 std away: clipped at 10
    expected = np.clip((x - mean) / np.sqrt(var + 1e-8), -10, 10)
    np.testing.assert_allclose(N.normalize(stats, jnp.asarray(x)), expected, rtol=1e-3)


def test_observation_statistics_are_learnt_in_the_rollout_and_used_in_evaluation():
    """ppo.normalize_obs: the rollout merges each batch of mu into the statistics (count:
    one per env and decision) and stores the normalised input; evaluation acts on mu
    normalised by the saved statistics, unchanged."""
    from ceril_jax.ppo.trainer import make_policy, make_train

    trainer = make_train(tiny(model="state", **{"ppo.normalize_obs": True, "ppo.num_steps": 32}))
    runner = trainer.init(jax.random.PRNGKey(0))
    after, traj = jax.jit(trainer.rollout)(runner)
    stats = jax.tree.map(np.asarray, after.normalizer["obs"])
    mu = np.asarray(traj.physics).reshape(-1, 4)  # the rollout's raw observations, 32 x 4 of them
    np.testing.assert_allclose(float(stats["count"]), 128 + 1e-4, rtol=1e-6)
    mean, var = numpy_stats(mu)
    np.testing.assert_allclose(stats["mean"], mean, atol=1e-6)
    np.testing.assert_allclose(stats["var"], var, rtol=1e-4)
    assert np.abs(np.asarray(traj.obs)[-1] - np.asarray(traj.physics)[-1]).max() > 0.1  # stored normalised
    n = 8
    state = jax.vmap(trainer.eval_env.reset)(jax.random.split(jax.random.PRNGKey(1), n))
    _, out = jax.jit(make_policy(trainer.setup, after.policy_params))(
        state.obs, state.info["frame_valid"], trainer.model.initial_carry(n), jnp.ones(n, bool), jax.random.PRNGKey(2)
    )
    x = np.clip((np.asarray(state.obs) - stats["mean"]) / np.sqrt(stats["var"] + 1e-8), -10, 10)
    want = trainer.model.module.apply(after.params, jnp.asarray(x), trainer.model.initial_carry(n), jnp.ones(n, bool))
    np.testing.assert_allclose(out.value, want.value, rtol=1e-5, atol=1e-6)


def test_annealed_rate_follows_env_steps_not_decisions():
    """anneal_lr: the rate before each update is lr (1 - env steps done / total_steps),
    so with decisions of half an env step (control.max_substeps=1 of N = 2) it is still
    above 0 after the decision count of `total_steps` and the run is not left at lr 0."""
    from ceril_jax.ppo.trainer import make_train

    cfg = tiny(
        model="state",
        updates_per_chunk=1,
        **{"ppo.anneal_lr": True, "control.max_substeps": 1, "total_steps": 64, "ppo.lr": 1e-3},
    )
    trainer = make_train(cfg)
    runner = trainer.init(jax.random.PRNGKey(0))
    rates, steps = [], []
    for _ in range(4):  # 32 decisions an update of 0.5 env steps each: 16 env steps
        steps.append(int(runner.substeps) / cfg.sim.substeps)
        runner, _ = trainer.train_chunk(runner)
        rates.append(float(runner.opt_state[0].hyperparams["learning_rate"]))
    assert steps == [0, 16, 32, 48]  # exactly: an integer count of sub-steps
    np.testing.assert_allclose(rates, [1e-3 * (1 - s / 64) for s in steps], rtol=1e-5)
    assert rates[-1] > 0  # two updates past 64 decisions, a quarter of the rate left
    # At the budget (64 env steps), a chunk performs no update: the run stops there.
    after, metrics = trainer.train_chunk(runner)
    assert int(runner.substeps) == 64 * cfg.sim.substeps and float(metrics["performed"][0]) == 0
    assert int(after.update) == int(runner.update) and int(after.substeps) == int(runner.substeps)


def test_projection_targets_in_units_of_their_running_statistics():
    """ppo.normalize_targets: the rollout merges mu into the target statistics and the
    projection loss compares the head with mu in those units (NumPy, from the rollout's
    own targets), and evaluation reads the estimate back in mu's units; without it, mu in
    plain units throughout."""
    from ceril_jax.ppo import normalize as N
    from ceril_jax.ppo.trainer import make_train

    overrides = {"model": "ceril", "ppo.proj_normalize": False, "ppo.num_steps": 32}
    trainer = make_train(tiny(**overrides, **{"ppo.normalize_targets": True}))
    after, traj = jax.jit(trainer.rollout)(trainer.init(jax.random.PRNGKey(0)))
    stats = jax.tree.map(np.asarray, after.normalizer["targets"])
    mu = np.asarray(traj.physics).reshape(-1, 4)
    np.testing.assert_allclose(stats["mean"], numpy_stats(mu)[0], atol=1e-6)
    flat = lambda x: x.reshape((-1,) + x.shape[2:])
    out = jax.jit(trainer.model.module.apply)(
        after.params,
        flat(traj.obs),
        jax.tree.map(flat, traj.carry),
        flat(traj.reset),
        flat(traj.valid),
    )
    scaled = np.clip((mu - stats["mean"]) / np.sqrt(stats["var"] + 1e-8), -10, 10)
    projection = np.asarray(out.projection)
    np.testing.assert_allclose(
        trainer.projection_loss(after.params, after.normalizer, traj), np.abs(projection - scaled).mean(), rtol=1e-5
    )
    plain = make_train(tiny(**overrides))
    plain_stats = plain.init(jax.random.PRNGKey(0)).normalizer
    assert plain_stats == {}
    np.testing.assert_allclose(
        plain.projection_loss(after.params, plain_stats, traj), np.abs(projection - mu).mean(), rtol=1e-5
    )
    # What evaluation films and the diagnostics read: the estimate back in mu's units.
    in_mu = N.projection_in_mu_units(after.normalizer, projection)
    np.testing.assert_allclose(in_mu, projection * np.sqrt(stats["var"] + 1e-8) + stats["mean"], rtol=1e-5, atol=1e-6)
    np.testing.assert_array_equal(N.projection_in_mu_units(plain_stats, projection), projection)


def test_reward_scaling_divides_by_the_running_std_of_the_discounted_return():
    """ppo.normalize_reward (SB3's norm_reward): each decision's reward over the std of
    the discounted returns seen so far (gamma^Delta per decision, reset where an episode
    ended), from a NumPy loop over the same rollout without scaling (the rewards do not
    change the actions)."""
    from ceril_jax.ppo.trainer import make_train

    overrides = {"model": "state", "ppo.num_steps": 32, "ppo.gamma": 0.9}
    rollouts = []
    for extra in ({}, {"ppo.normalize_reward": True}):
        trainer = make_train(tiny(**overrides, **extra))
        rollouts.append(jax.jit(trainer.rollout)(trainer.init(jax.random.PRNGKey(0)))[1])
    plain, scaled = rollouts
    raw, delta, done = (np.asarray(x, np.float64) for x in (plain.reward, plain.delta, plain.done))
    returns, seen, want = np.zeros(raw.shape[1]), [], np.zeros_like(raw)
    for t in range(raw.shape[0]):
        returns = returns * 0.9 ** delta[t] + raw[t]
        seen.extend(returns)
        mean, var = numpy_stats(np.array(seen)[:, None])
        want[t] = np.clip(raw[t] / np.sqrt(var[0] + 1e-8), -10, 10)
        returns = returns * (1 - done[t])
    assert done.any() and np.abs(want - raw).max() > 0.1
    np.testing.assert_allclose(scaled.reward, want, rtol=1e-4)
    np.testing.assert_array_equal(scaled.action, plain.action)


def test_evaluate_returns_equal_a_plain_loop_per_episode():
    """`trainer.evaluate` (batched, masked after each episode's end) against one episode at
    a time in a Python loop: env.step until done, the greedy action of the same policy."""
    from ceril_jax.ppo.trainer import make_train

    trainer = make_train(tiny(model="state", **{"eval_episodes": 3}))
    runner = trainer.init(jax.random.PRNGKey(0))
    params, key = runner.params, jax.random.PRNGKey(7)
    batched = np.asarray(trainer.evaluate(runner.policy_params, key))
    env, module = trainer.eval_env.env, trainer.model.module
    step = jax.jit(env.step)
    greedy = jax.jit(lambda obs: module.apply(params, obs[None], (), jnp.ones(1, bool)).policy.mode()[0])
    reset_keys = jax.random.split(jax.random.split(key)[0], 3)  # evaluation's own reset seeds
    for i in range(3):
        state, total = env.reset(reset_keys[i]), 0.0
        for _ in range(trainer.max_decisions):
            state = step(state, greedy(state.obs))
            total += float(state.reward)
            if float(state.done) > 0:
                break
        np.testing.assert_allclose(batched[i], total, rtol=1e-5)
    assert len(set(np.round(batched, 3))) > 1  # three different episodes


def test_pendulum_rollout_stores_the_gaussian_log_density_of_its_actions():
    """The continuous-action path: the log-probabilities PPO's ratio divides by are the
    diagonal Gaussian's log density of the stored actions (NumPy, from the policy's mean
    and std recomputed on the stored observations), and the torques are not all clipped."""
    from ceril_jax.ppo.trainer import make_train

    trainer = make_train(tiny(env="pendulum", model="state"))
    runner = trainer.init(jax.random.PRNGKey(0))
    _, traj = jax.jit(trainer.rollout)(runner)
    module = trainer.model.module
    obs = np.asarray(traj.obs).reshape(-1, traj.obs.shape[-1])
    policy = module.apply(runner.params, jnp.asarray(obs), (), jnp.zeros(obs.shape[0], bool)).policy
    mean, std = np.asarray(policy.mean), np.exp(np.asarray(policy.log_std))
    action = np.asarray(traj.action).reshape(mean.shape)
    density = np.sum(-0.5 * ((action - mean) / std) ** 2 - np.log(std) - 0.5 * np.log(2 * np.pi), axis=-1)
    np.testing.assert_allclose(np.asarray(traj.log_prob).reshape(-1), density, rtol=1e-4, atol=1e-4)
    assert action.shape[-1] == 1 and np.abs(action).min() < 2.0 and np.std(action) > 0.1


def test_auto_reset_starts_a_fresh_episode_after_each_end():
    """After a decision that ended an episode the env continues from gymnasium's reset
    distribution (CartPole: every component in [-0.05, 0.05]); the others continue."""
    from ceril_jax.ppo.trainer import make_train

    trainer = make_train(tiny(model="state", **{"ppo.num_steps": 80}))
    _, traj = jax.jit(trainer.rollout)(trainer.init(jax.random.PRNGKey(1)))
    done, mu = np.asarray(traj.done) > 0, np.asarray(traj.physics)
    ended = np.argwhere(done[:-1])
    assert len(ended) >= 2
    for t, e in ended:
        assert np.abs(mu[t + 1, e]).max() <= 0.05, (t, e, mu[t + 1, e])
    # a continuing env moves on from where it was (the pole has left the reset box)
    assert (np.abs(mu[1:][~done[:-1]]) > 0.05).any()


@pytest.mark.slow
def test_ppo_learns_cartpole_from_the_state():
    """Learning at all: the CartPole state preset lifts the greedy policy from about 10 to
    at least 200 within 30k env steps (it reaches 500 at 15-20k in docs/RESULTS.md)."""
    from ceril_jax.ppo.trainer import make_train

    trainer = make_train(C.parse(["env=cartpole", "model=state", "updates_per_chunk=40", "eval_episodes=10"]))
    runner = trainer.init(jax.random.PRNGKey(0))
    before = float(np.mean(trainer.evaluate(runner.policy_params, jax.random.PRNGKey(5))))
    for _ in range(3):  # 3 x 40 updates x 256 decisions = 30,720 env steps
        runner, _ = trainer.train_chunk(runner)
    after = float(np.mean(trainer.evaluate(runner.policy_params, jax.random.PRNGKey(5))))
    assert before < 100 and after >= 200, (before, after)


def test_evaluation_keys_are_no_seeds_training_key():
    """A run's evaluations start from its seed's key folded with a stream of their own,
    not from another seed's training key (threefry's `PRNGKey(s)` is [0, s])."""
    from ceril_jax.run_folder import evaluation_key

    keys = [np.asarray(jax.random.key_data(evaluation_key(seed))) for seed in range(4)]
    assert all(int(k[0]) != 0 for k in keys) and len({tuple(k) for k in keys}) == 4


def test_every_preset_builds():
    """Each model's preset on each env builds its trainer and its initial runner
    (`jax.eval_shape` of `init`: nothing compiles or runs), with the preset's env batch."""
    from ceril_jax.ppo.trainer import make_train

    for env in C.ENVS:
        for model in C.MODELS:
            cfg = C.parse([f"env={env}", f"model={model}"])
            runner = jax.eval_shape(make_train(cfg).init, jax.random.PRNGKey(0))
            assert runner.reset.shape == (cfg.ppo.num_envs,), (env, model)


def test_heads_gate_reads_the_rollouts_projection_error():
    """ppo.heads_gate: the heads learn from a rollout only when the encoder's error on it,
    computed here in NumPy from the estimates the heads read and mu, is below the gate:
    a gate just under the first rollout's error keeps the heads (and their Adam state) at
    init while the encoder learns; one just over it lets them learn."""
    from ceril_jax.ppo.trainer import make_train, split_params

    base = {"net.detach_encoder": True, "net.head_input": "projection", "net.head_stack": 2}
    probe = make_train(tiny(model="naturecnn_e", updates_per_chunk=1, **base))
    runner = probe.init(jax.random.PRNGKey(0))
    _, traj = jax.jit(probe.rollout)(runner)
    physics = np.asarray(traj.physics, np.float64).reshape(-1, 4)
    estimate = np.asarray(traj.head_input, np.float64).reshape(-1, 8)[:, 4:]  # the current of two stacked
    error = np.mean(np.abs(estimate - physics) / (physics.std(axis=0) + 1e-3))
    same = _same_arrays
    for margin in (0.98, 1.02):
        gate = {"ppo.heads_gate": margin * error}
        after, metrics = make_train(tiny(model="naturecnn_e", updates_per_chunk=1, **base, **gate)).train_chunk(runner)
        (h0, b0), (h1, b1) = split_params(runner.params), split_params(after.params)
        frozen = margin < 1
        assert not same(b0, b1), margin
        assert same(h0, h1) == frozen and same(runner.opt_state[0], after.opt_state[0]) == frozen, margin
        assert float(np.asarray(metrics["heads_frozen"]).ravel()[0]) == float(frozen), margin
