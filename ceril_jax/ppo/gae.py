"""Continuous-time returns and generalised advantage estimation (paper section 3).

Decision k happens at time tau_k and holds for an interval of Delta_k original env steps
(sub-steps count 1/N each). Its reward is the discounted integral of the reward density
over the interval, sum_j gamma^(t_j - tau_k) r_j over its sub-steps; GAE then uses
gamma^Delta and (gamma lambda)^Delta in place of gamma and gamma lambda. Truncation
bootstraps from the value of the final observation, termination does not.

Not rlax's `truncated_generalized_advantage_estimation` (rlax 0.1.9 runs on the
installed JAX, and takes per-step discounts and lambdas): it reads one value sequence as
both the bootstrap of decision k and the baseline of decision k + 1, and after a
truncation those differ (the episode's final observation, the reset state's).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp


def interval_reward(substep_rewards, substep_valid, substeps_per_step: int, gamma: float):
    """[..., N] sub-step rewards -> (discounted interval reward, Delta in env steps)."""
    offset = jnp.cumsum(substep_valid, axis=-1) - substep_valid  # sub-steps before j
    discount = gamma ** (offset / substeps_per_step)
    reward = jnp.sum(jnp.where(substep_valid, discount * substep_rewards, 0.0), axis=-1)
    return reward, decision_substeps(substep_valid) / substeps_per_step


def decision_substeps(substep_valid) -> jax.Array:
    """[..., N] sub-step validity -> int32 sub-steps each decision held for: the exact
    count the env-step counter adds up (env steps = sub-steps / N, divided only to report)."""
    return jnp.sum(substep_valid, axis=-1, dtype=jnp.int32)


def next_values(values, last_value, final_values, done):
    """V of the observation after each decision of a rollout [T, ...]: the next decision's
    value (`last_value`, after the rollout's end, for the last), except where the episode
    ended at the decision, where it is the value of its final observation, before the
    reset (`final_values`; termination then drops it in `continuous_gae`)."""
    following = jnp.concatenate([values[1:], last_value[None]])
    return jnp.where(done > 0, final_values, following)


def continuous_gae(rewards, values, next_values, deltas, terminated, done, gamma: float, lam: float):
    """Advantages and returns over a rollout [T, ...].

    rewards: discounted interval rewards; values: V(s_k); next_values: V of the
    observation that follows decision k (for an episode that ended, its final
    observation, before any reset); deltas: interval lengths in env steps; terminated:
    the episode terminated at k (no bootstrap); done: it ended at k (terminated or
    truncated: the advantage does not propagate across).
    """
    discount = gamma**deltas
    trace = (gamma * lam) ** deltas
    td = rewards + discount * (1.0 - terminated) * next_values - values

    def body(next_adv, x):
        td_k, trace_k, done_k = x
        adv = td_k + trace_k * (1.0 - done_k) * next_adv
        return adv, adv

    _, adv = jax.lax.scan(body, jnp.zeros_like(values[0]), (td, trace, done.astype(values.dtype)), reverse=True)
    return adv, adv + values
