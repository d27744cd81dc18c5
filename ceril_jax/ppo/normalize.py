"""Running mean and variance of a stream of vectors: observation normalisation.

As stable-baselines3's `VecNormalize` (and PureJaxRL's `NormalizeVecObservation`): the
statistics start at mean 0, variance 1 and a pseudo-count of 1e-4, take every batch of
observations the rollout sees (Chan et al.'s parallel update), and normalise as
`clip((x - mean) / sqrt(var + 1e-8), -10, 10)`. Evaluation reads them unchanged.

A run's statistics are its normalizer (brax's `normalizer_params`): a dict holding
`OBSERVATIONS`, `TARGETS` and `RETURNS` where the run keeps them, apart from the
model's parameters, in the trainer's `Runner.normalizer`; acting reads it beside the
parameters (`ppo.trainer.PolicyParams`), checkpoints save it with the runner.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

OBSERVATIONS = "obs"  # the model's input (model=state: mu)
TARGETS = "targets"  # the projection head's targets (mu): the head predicts mu in these units
RETURNS = "returns"  # the discounted return, whose std scales the rewards (ppo.normalize_reward)
# Checkpoints written before the normalizer had its own field kept the statistics in
# the model's variables, under these names (`ppo.trainer.from_older_layout` moves them).
VARIABLE_NAMES = {"obs_stats": OBSERVATIONS, "target_stats": TARGETS, "return_stats": RETURNS}
EPSILON = 1e-8
CLIP = 10.0


def init_stats(size: int) -> dict:
    return {"mean": jnp.zeros(size), "var": jnp.ones(size), "count": jnp.float32(1e-4)}


def update_stats(stats: dict, batch: jax.Array) -> dict:
    """Merge a batch [B, D] of observations into the statistics."""
    batch_mean = jnp.mean(batch, axis=0)
    batch_var = jnp.var(batch, axis=0)
    n = jnp.float32(batch.shape[0])
    total = stats["count"] + n
    delta = batch_mean - stats["mean"]
    mean = stats["mean"] + delta * n / total
    m2 = stats["var"] * stats["count"] + batch_var * n + delta**2 * stats["count"] * n / total
    return {"mean": mean, "var": m2 / total, "count": total}


def normalize(stats: dict, x: jax.Array) -> jax.Array:
    return jnp.clip((x - stats["mean"]) / jnp.sqrt(stats["var"] + EPSILON), -CLIP, CLIP)


def denormalize(stats: dict, z: jax.Array) -> jax.Array:
    """Back from running units to the original ones (the projection head's estimate of mu)."""
    return z * jnp.sqrt(stats["var"] + EPSILON) + stats["mean"]


def projection_in_mu_units(normalizer: dict, projection: jax.Array) -> jax.Array:
    """The projection head's estimate of mu in mu's own units: denormalised by the target
    statistics where the run has them (`ppo.normalize_targets`), else as it is."""
    stats = normalizer.get(TARGETS)
    return projection if stats is None else denormalize(stats, projection)


def scale(stats: dict, x: jax.Array) -> jax.Array:
    """`x` in units of the statistics' std, not centred (SB3's reward normalisation)."""
    return jnp.clip(x / jnp.sqrt(stats["var"] + EPSILON), -CLIP, CLIP)
