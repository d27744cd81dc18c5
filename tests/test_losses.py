"""PPO's losses and minibatch loop against NumPy written out here."""

from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from ceril_jax.config import PPOConfig
from ceril_jax.ppo import losses
from ceril_jax.ppo import normalize as running


class FixedPolicy:
    """A 'distribution' whose log-probs and entropies are given arrays."""

    def __init__(self, log_prob, entropy):
        self._log_prob, self._entropy = log_prob, entropy

    def log_prob(self, _action):
        return self._log_prob

    def entropy(self):
        return self._entropy


class Minibatch(NamedTuple):
    action: jax.Array
    log_prob: jax.Array


@pytest.mark.parametrize("value_loss,normalize", [("mse", True), ("l1", False)])
def test_ppo_terms_match_numpy(value_loss, normalize):
    rng = np.random.default_rng(0)
    n = 64
    new_lp, old_lp = rng.normal(-1.0, 0.3, n), rng.normal(-1.0, 0.3, n)
    adv, value, ret, ent = rng.normal(0, 2, n), rng.normal(0, 1, n), rng.normal(0, 1, n), rng.uniform(0.1, 1, n)
    p = PPOConfig(clip=0.2, vf_coef=0.5, ent_coef=0.01, value_loss=value_loss, normalize_advantages=normalize)
    f32 = lambda x: jnp.asarray(x, jnp.float32)
    loss, parts = losses.ppo_terms(
        FixedPolicy(f32(new_lp), f32(ent)), f32(value), Minibatch(f32(np.zeros(n)), f32(old_lp)), f32(adv), f32(ret), p
    )
    # NumPy, term by term
    ratio = np.exp(new_lp - old_lp)
    a = (adv - adv.mean()) / (adv.std() + 1e-8) if normalize else adv
    surrogate = -np.mean(np.minimum(ratio * a, np.clip(ratio, 0.8, 1.2) * a))
    v = np.mean(np.abs(value - ret)) if value_loss == "l1" else 0.5 * np.mean((value - ret) ** 2)
    expected = surrogate + 0.5 * v - 0.01 * ent.mean()
    np.testing.assert_allclose(float(parts["policy_loss"]), surrogate, rtol=1e-5)
    np.testing.assert_allclose(float(parts["value_loss"]), v, rtol=1e-5)
    np.testing.assert_allclose(float(loss), expected, rtol=1e-5)
    np.testing.assert_allclose(
        float(parts["approx_kl"]), np.mean((ratio - 1) - (new_lp - old_lp)), rtol=1e-4, atol=1e-7
    )


class TimedMinibatch(NamedTuple):
    action: jax.Array
    log_prob: jax.Array
    delta: jax.Array


@pytest.mark.parametrize("value_loss", ["mse", "l1"])
def test_time_weighting_weighs_each_decision_by_its_interval(value_loss):
    """`ppo.time_weighting`: the terms as interval-weighted means (NumPy, with the
    weights delta / mean(delta) written out); with equal intervals the unweighted loss."""
    rng = np.random.default_rng(3)
    n = 48
    new_lp, old_lp = rng.normal(-1.0, 0.3, n), rng.normal(-1.0, 0.3, n)
    adv, value, ret, ent = rng.normal(0, 2, n), rng.normal(0, 1, n), rng.normal(0, 1, n), rng.uniform(0.1, 1, n)
    delta = rng.integers(1, 6, n).astype(np.float64) / 5  # 1..5 sub-steps of N = 5
    f32 = lambda x: jnp.asarray(x, jnp.float32)  # noqa: E731
    common = dict(clip=0.2, vf_coef=0.5, ent_coef=0.01, value_loss=value_loss, normalize_advantages=True)

    def terms(intervals, weighted):
        p = PPOConfig(time_weighting=weighted, **common)
        mb = TimedMinibatch(f32(np.zeros(n)), f32(old_lp), f32(intervals))
        return losses.ppo_terms(FixedPolicy(f32(new_lp), f32(ent)), f32(value), mb, f32(adv), f32(ret), p)

    w = delta / delta.mean()
    ratio = np.exp(new_lp - old_lp)
    a = (adv - adv.mean()) / (adv.std() + 1e-8)
    surrogate = -np.mean(w * np.minimum(ratio * a, np.clip(ratio, 0.8, 1.2) * a))
    err = value - ret
    v = np.mean(w * np.abs(err)) if value_loss == "l1" else 0.5 * np.mean(w * err**2)
    loss, parts = terms(delta, True)
    np.testing.assert_allclose(float(parts["policy_loss"]), surrogate, rtol=1e-5)
    np.testing.assert_allclose(float(parts["value_loss"]), v, rtol=1e-5)
    np.testing.assert_allclose(float(parts["entropy"]), np.mean(w * ent), rtol=1e-5)
    np.testing.assert_allclose(float(loss), surrogate + 0.5 * v - 0.01 * np.mean(w * ent), rtol=1e-5)
    # every interval equal: the same numbers as without the weighting
    equal = np.full(n, 0.6)
    for (a_loss, a_parts), (b_loss, b_parts) in [(terms(equal, True), terms(equal, False))]:
        np.testing.assert_allclose(float(a_loss), float(b_loss), rtol=1e-6)
        for k in a_parts:
            np.testing.assert_allclose(float(a_parts[k]), float(b_parts[k]), rtol=1e-6, atol=1e-8)
    assert abs(float(terms(delta, False)[0]) - float(loss)) > 1e-4  # unequal intervals: another loss


def test_clipping_stops_the_gradient_outside_the_trust_region():
    p = PPOConfig(clip=0.2, normalize_advantages=False, vf_coef=0.0)
    old = jnp.zeros(3)
    adv = jnp.array([1.0, 1.0, -1.0])

    def surrogate(new):
        return losses.ppo_terms(
            FixedPolicy(new, jnp.zeros(3)), jnp.zeros(3), Minibatch(old, old), adv, jnp.zeros(3), p
        )[0]

    # ratios e^0.5 > 1.2 (positive advantage: clipped), 1 (inside), e^-0.5 < 0.8 (negative advantage: clipped)
    grads = jax.grad(surrogate)(jnp.array([0.5, 0.0, -0.5]))
    np.testing.assert_allclose(np.asarray(grads), [0.0, -1.0 / 3, 0.0], atol=1e-7)


def test_projection_error_matches_numpy():
    rng = np.random.default_rng(1)
    physics = rng.normal([0.0, 5.0], [0.1, 3.0], size=(32, 2)).astype(np.float32)
    projection = physics + rng.normal(0, 0.05, size=(32, 2)).astype(np.float32)
    stats = {"mean": jnp.array([0.01, 4.0]), "var": jnp.array([0.02, 8.0]), "count": jnp.float32(100.0)}
    plain = losses.projection_error(jnp.asarray(projection), jnp.asarray(physics), None, False)
    np.testing.assert_allclose(float(plain), np.mean(np.abs(projection - physics)), rtol=1e-5)
    target = (physics - np.array([0.01, 4.0])) / np.sqrt(np.array([0.02, 8.0]) + running.EPSILON)
    err = np.abs(projection - target) / (target.std(axis=0) + 1e-3)
    scaled = losses.projection_error(jnp.asarray(projection), jnp.asarray(physics), stats, True)
    np.testing.assert_allclose(float(scaled), err.mean(), rtol=1e-4)


def test_epochs_visit_every_item_once_per_epoch():
    flat = jnp.arange(12.0)

    def step(carry, mb):
        return carry + mb.sum(), {"size": jnp.float32(mb.shape[0]), "sum": mb.sum()}

    total, metrics = losses.epochs(3, 4, step, jnp.float32(0), flat, jax.random.PRNGKey(0))
    assert float(total) == 3 * 66.0  # three passes over 0..11
    assert float(metrics["size"]) == 3.0 and float(metrics["sum"]) == 66.0 / 4  # minibatches of 3


def test_epochs_on_a_subset_visit_a_fresh_random_subset_each_epoch():
    items, count, size, n_epochs = 32, 2, 4, 5
    flat = jnp.arange(items)

    def step(visits, mb):  # visits [epoch, item]: how often each epoch's minibatches held the item
        epoch = jnp.argmax(jnp.sum(visits, axis=1) < count * size)  # the first epoch not yet full
        return visits.at[epoch, mb].add(1), {"size": jnp.float32(mb.shape[0])}

    start = jnp.zeros((n_epochs, items), jnp.int32)
    visits, metrics = losses.epochs(n_epochs, count, step, start, flat, jax.random.PRNGKey(0), minibatch_size=size)
    visits = np.asarray(visits)
    assert float(metrics["size"]) == size
    np.testing.assert_array_equal(visits.sum(axis=1), count * size)  # 8 of the 32 items per epoch
    assert visits.max() == 1  # no item twice within an epoch
    assert len({tuple(np.flatnonzero(v)) for v in visits}) == n_epochs  # a new subset each epoch


def test_projection_minibatches_follow_the_fraction():
    rollout = dict(num_envs=64, num_steps=32, minibatch_size=512)  # 2,048 decisions
    assert PPOConfig(**rollout).projection_minibatches() == (4, 512)
    assert PPOConfig(**rollout, proj_fraction=0.5).projection_minibatches() == (2, 512)
    assert PPOConfig(**rollout, proj_fraction=0.25, proj_minibatch_size=128).projection_minibatches() == (4, 128)


class Rollout(NamedTuple):
    obs: jax.Array
    valid: jax.Array
    reset: jax.Array
    physics: jax.Array
    carry: jax.Array


def test_decision_sequences_are_consecutive_decisions_of_one_env():
    T, E, K = 6, 3, 2
    code = np.arange(T)[:, None] * 10 + np.arange(E)[None, :]  # decision t of env e -> 10 t + e
    traj = Rollout(*(jnp.asarray(code) for _ in range(4)), carry=jnp.asarray(code) + 1000)
    seqs = losses.decision_sequences(traj, K)
    expected_obs, expected_carry = [], []
    for block in range(T // K):  # a NumPy loop over blocks of K decisions, env by env
        for e in range(E):
            expected_obs.append([code[block * K + k, e] for k in range(K)])
            expected_carry.append(code[block * K, e] + 1000)
    np.testing.assert_array_equal(np.asarray(seqs.obs), expected_obs)
    np.testing.assert_array_equal(np.asarray(seqs.physics), expected_obs)
    np.testing.assert_array_equal(np.asarray(seqs.carry), expected_carry)
