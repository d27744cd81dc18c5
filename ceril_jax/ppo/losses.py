"""PPO's losses, the projection loss and the minibatch loop, as pure functions.

Kept apart from the trainer (as brax keeps `losses.py`) so that each can be tested on
its own: `ppo_terms` is the clipped surrogate, the value loss and the entropy of a
minibatch; `projection_error` the encoder's loss against mu; `joint_loss`,
`heads_loss` and `body_loss` apply the agent and combine them for the two update paths,
`joint_update` (end to end) and `detached_update` (heads and a detached encoder apart);
`epochs` runs shuffled minibatch passes of any step function. The clipped surrogate is
rlax's `clipped_surrogate_pg_loss` in one line; rlax is not a dependency (see
ppo/gae.py and nets/distributions.py).
"""

from __future__ import annotations

from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import optax

from ceril_jax.config import PPOConfig
from ceril_jax.ppo import normalize as running


class ProjectionBatch(NamedTuple):
    """What the encoder's projection loss reads: sequences [B, K] of consecutive
    decisions (K = ppo.proj_sequence), with the carry [B] before the first."""

    obs: jax.Array
    valid: jax.Array
    reset: jax.Array
    physics: jax.Array
    carry: Any


def split_params(params):
    """{"params": {...}} -> (heads, body): actor-critic heads, and everything else."""
    inner = params["params"]
    return inner["heads"], {k: v for k, v in inner.items() if k != "heads"}


def join_params(heads, body):
    return {"params": {**body, "heads": heads}}


def ppo_terms(policy, value, mb, advantages, returns, p: PPOConfig):
    """The PPO loss of a minibatch (`mb`: its actions, the rollout's log-probs and each
    decision's interval `delta`) and its parts: clipped surrogate, value loss
    (`p.value_loss`), entropy, approximate KL. With `p.time_weighting` each decision's
    terms count in proportion to its interval, as the paper integrates them over time
    (eqs. 6-9): the means become interval-weighted means."""
    log_prob = policy.log_prob(mb.action)
    ratio = jnp.exp(log_prob - mb.log_prob)
    adv = advantages
    if p.normalize_advantages:
        adv = (adv - adv.mean()) / (adv.std() + 1e-8)
    if p.time_weighting:
        weights = mb.delta / jnp.mean(mb.delta)
        mean = lambda x: jnp.mean(weights * x)  # noqa: E731
    else:
        mean = jnp.mean
    pg_loss = -mean(jnp.minimum(ratio * adv, jnp.clip(ratio, 1 - p.clip, 1 + p.clip) * adv))
    err = value - returns
    value_loss = mean(jnp.abs(err)) if p.value_loss == "l1" else 0.5 * mean(err**2)
    entropy = mean(policy.entropy())
    loss = pg_loss + p.vf_coef * value_loss - p.ent_coef * entropy
    approx_kl = jnp.mean((ratio - 1) - (log_prob - mb.log_prob))
    return loss, dict(policy_loss=pg_loss, value_loss=value_loss, entropy=entropy, approx_kl=approx_kl)


def projection_error(projection, physics, target_stats, proj_normalize: bool):
    """Mean absolute error of the projection head against mu at the observation's time.
    With running target statistics, mu in their units (the head, and the heads that read
    it, work in those units); with `proj_normalize`, each component's error in units of
    its spread in the minibatch, so that a small-range component (CartPole's angle,
    +-0.21 rad) weighs as much as a large one."""
    if target_stats is not None:
        physics = running.normalize(target_stats, physics)
    err = jnp.abs(projection - physics)
    if proj_normalize:
        spread = jnp.std(physics.reshape(-1, physics.shape[-1]), axis=0)
        err = err / (jax.lax.stop_gradient(spread) + 1e-3)
    return jnp.mean(err)


def with_teacher(loss, metrics, policy, mb, p: PPOConfig):
    """The PPO loss with `p.teacher_coef` times KL(teacher || actor) added, where the
    rollout recorded a teacher's distributions (`teacher=`; else None)."""
    if mb.teacher is None:
        return loss, metrics
    kl = jnp.mean(mb.teacher.kl(policy))
    return loss + p.teacher_coef * kl, dict(metrics, teacher_kl=kl)


def joint_loss(agent, p: PPOConfig, params, mb, advantages, returns, target_stats):
    """End to end: the PPO loss and the weighted projection loss, through the encoder."""
    out = agent.apply(params, mb.obs, mb.carry, mb.reset, mb.valid, critic_state=mb.critic_state)
    loss, metrics = ppo_terms(out.policy, out.value, mb, advantages, returns, p)
    loss, metrics = with_teacher(loss, metrics, out.policy, mb, p)
    proj = projection_error(out.projection, mb.physics, target_stats, p.proj_normalize)
    total = loss + p.proj_coef * proj
    return total, dict(metrics, projection_loss=proj, loss=total)


def heads_loss(agent, p: PPOConfig, heads, mb, advantages, returns):
    """Detached encoder: the PPO loss of the heads on the inputs the rollout computed."""
    policy, value = agent.apply({"params": {"heads": heads}}, mb.head_input, mb.critic_state, method=agent.heads_only)
    loss, metrics = ppo_terms(policy, value, mb, advantages, returns, p)
    loss, metrics = with_teacher(loss, metrics, policy, mb, p)
    return loss, dict(metrics, loss=loss)


def body_loss(agent, p: PPOConfig, num_substeps: int, body, heads, mb: ProjectionBatch, target_stats):
    """Detached encoder: the projection loss of the encoder and projection head, on
    sequences of `p.proj_sequence` decisions (one: from each decision's stored carry)."""
    params = join_params(jax.lax.stop_gradient(heads), body)
    K, N = p.proj_sequence, num_substeps
    if K == 1:  # one decision from its stored carry (any encoder)
        projection = agent.apply(params, mb.obs[:, 0], mb.carry, mb.reset[:, 0], mb.valid[:, 0]).projection[:, None]
    else:
        # mb: sequences [S, K, ...] of consecutive decisions from the carry before the
        # first; the bins of all K run as one sequence, episode starts cut inside it.
        S = mb.reset.shape[0]
        starts = jnp.zeros(mb.valid.shape, bool).at[:, :, 0].set(mb.reset)
        bins = lambda x: x.reshape((S, K * N) + x.shape[3:])
        projection = agent.apply(
            params, bins(mb.obs), mb.carry, jnp.zeros(S, bool), bins(mb.valid), bins(starts), N
        ).projection
    proj = projection_error(projection, mb.physics, target_stats, p.proj_normalize)
    return p.proj_coef * proj, dict(projection_loss=proj)


def decision_sequences(traj, K: int) -> ProjectionBatch:
    """A rollout's [T, E] decisions -> [T / K * E] sequences of K consecutive decisions of
    one env, with the carry before each sequence."""
    steps, envs = traj.reset.shape

    def split(x):
        x = jnp.swapaxes(x.reshape((steps // K, K) + x.shape[1:]), 1, 2)  # [T/K, E, K, ...]
        return x.reshape((steps // K * envs, K) + x.shape[3:])

    carry = jax.tree.map(lambda c: split(c)[:, 0], traj.carry)
    return ProjectionBatch(
        obs=split(traj.obs),
        valid=split(traj.valid),
        reset=split(traj.reset),
        physics=split(traj.physics),
        carry=carry,
    )


def apply_grads(grads, state, tree, optimizer):
    updates, state = optimizer.update(grads, state, tree)
    return optax.apply_updates(tree, updates), state


def epochs(n_epochs: int, num_minibatches: int, step_fn, carry, flat, key, minibatch_size: int | None = None):
    """`n_epochs` passes over `num_minibatches` shuffled minibatches of `flat` (items
    along the leading axis), through `step_fn(carry, minibatch) -> (carry, metrics)`;
    the metrics averaged over all of them. Minibatches hold `minibatch_size` items
    (default: all items split evenly); fewer items than `flat` has make each pass a
    fresh random subset of it."""
    items = jax.tree.leaves(flat)[0].shape[0]
    size = minibatch_size or items // num_minibatches

    def minibatch_step(carry, indices):
        # Gather each minibatch where it is used: a shuffled copy of the whole batch
        # (event volumes: 256 MB at the CartPole defaults) would cost a pass more.
        return step_fn(carry, jax.tree.map(lambda x: x[indices], flat))

    def epoch(state, _):
        carry, key = state
        key, k_perm = jax.random.split(key)
        perm = jax.random.permutation(k_perm, items)[: num_minibatches * size].reshape(num_minibatches, size)
        carry, metrics = jax.lax.scan(minibatch_step, carry, perm)
        return (carry, key), metrics

    (carry, _), metrics = jax.lax.scan(epoch, (carry, key), None, length=n_epochs)
    return carry, jax.tree.map(jnp.mean, metrics)


class Optimisers(NamedTuple):
    """The two parameter groups' optimisers: the heads (actor, critic) and the body
    (encoder, projection). With a detached encoder they learn from different losses, and
    one Adam would keep moving the body on the heads' zero gradients by its momentum."""

    heads: optax.GradientTransformation
    body: optax.GradientTransformation


def learning_rates(p: PPOConfig) -> tuple[float, float]:
    """The heads' and the body's configured rates (the body's: `p.encoder_lr`, or `p.lr`)."""
    return p.lr, p.lr if p.encoder_lr is None else p.encoder_lr


def optimisers(p: PPOConfig) -> Optimisers:
    """Adam with global-norm clipping for each group (the body at `p.encoder_lr`). With
    `p.anneal_lr` the rate is a hyperparameter of the optimiser state, which
    `scale_learning_rates` sets before each update (SB3's progress_remaining)."""

    def adam(lr):
        make = lambda learning_rate: optax.chain(
            optax.clip_by_global_norm(p.max_grad_norm), optax.adam(learning_rate, eps=1e-5)
        )
        return optax.inject_hyperparams(make)(learning_rate=lr) if p.anneal_lr else make(lr)

    return Optimisers(*(adam(lr) for lr in learning_rates(p)))


def scale_learning_rates(p: PPOConfig, states, fraction):
    """The (heads', body's) optimiser states with their rates at `fraction` of the
    configured ones (`p.anneal_lr` only)."""
    return tuple(
        state._replace(hyperparams={**state.hyperparams, "learning_rate": lr * fraction})
        for state, lr in zip(states, learning_rates(p))
    )


def joint_update(agent, p: PPOConfig, opt: Optimisers, num_minibatches, heads, body, states, flat, target_stats, key):
    """End to end: `p.epochs` passes of the joint loss over the rollout `flat` (its
    transitions, advantages and returns); both groups step on every minibatch.
    -> (heads, body, (heads' state, body's state), metrics)."""

    def step(carry, mb):
        heads, body, hs, bs = carry
        tr, adv, ret = mb
        grads, metrics = jax.grad(joint_loss, argnums=2, has_aux=True)(
            agent, p, join_params(heads, body), tr, adv, ret, target_stats
        )
        g_heads, g_body = split_params(grads)
        heads, hs = apply_grads(g_heads, hs, heads, opt.heads)
        body, bs = apply_grads(g_body, bs, body, opt.body)
        return (heads, body, hs, bs), metrics

    (heads, body, hs, bs), metrics = epochs(p.epochs, num_minibatches, step, (heads, body, *states), flat, key)
    return heads, body, (hs, bs), metrics


def detached_update(
    agent, p: PPOConfig, num_substeps, opt: Optimisers, num_minibatches, heads, body, states, flat, traj, target_stats,
    warm, keys,
):  # fmt: skip
    """Detached encoder: the PPO epochs train the heads on the features the rollout
    already computed (the encoder gets no gradient from them), then the encoder and
    projection head learn from `p.proj_epochs` passes of the projection loss over the
    rollout `traj`'s decision sequences (each pass over `p.proj_fraction` of them, in
    minibatches of `p.proj_minibatch_size` decisions). While `warm` (the first
    `p.warmup_updates`) the heads keep their parameters, so that they do not chase
    features still forming.
    -> (heads, body, (heads' state, body's state), metrics)."""
    heads_state, body_state = states
    k_heads, k_body = keys

    def heads_step(carry, mb):
        heads, state = carry
        tr, adv, ret = mb
        grads, metrics = jax.grad(heads_loss, argnums=2, has_aux=True)(agent, p, heads, tr, adv, ret)
        return apply_grads(grads, state, heads, opt.heads), metrics

    def body_step(carry, mb):
        body, state = carry
        grads, metrics = jax.grad(body_loss, argnums=3, has_aux=True)(
            agent, p, num_substeps, body, heads, mb, target_stats
        )
        return apply_grads(grads, state, body, opt.body), metrics

    trained, metrics = epochs(p.epochs, num_minibatches, heads_step, (heads, heads_state), flat, k_heads)
    heads, heads_state = jax.tree.map(lambda old, new: jnp.where(warm, old, new), (heads, heads_state), trained)
    sequences = decision_sequences(traj, p.proj_sequence)
    proj_minibatches, proj_decisions = p.projection_minibatches()
    (body, body_state), body_metrics = epochs(
        p.proj_epochs, proj_minibatches, body_step, (body, body_state), sequences, k_body,
        minibatch_size=proj_decisions // p.proj_sequence,
    )  # fmt: skip
    return heads, body, (heads_state, body_state), {**metrics, **body_metrics}
