"""The two action distributions PPO needs, as pytrees with the same methods.

Not distrax's: distrax 0.1.9 (and rlax, through it) runs on the installed JAX but
requires `tfp-nightly`, a nightly build with no pinned release, for what is here a few
lines each (tested against NumPy's log-densities and entropies).
"""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
from flax import struct


@struct.dataclass
class Categorical:
    logits: jax.Array  # [..., n]

    def sample(self, key):
        return jax.random.categorical(key, self.logits)

    def mode(self):
        return jnp.argmax(self.logits, axis=-1)

    def log_prob(self, action):
        logp = jax.nn.log_softmax(self.logits)
        return jnp.take_along_axis(logp, action[..., None].astype(jnp.int32), axis=-1)[..., 0]

    def entropy(self):
        logp = jax.nn.log_softmax(self.logits)
        return -jnp.sum(jnp.exp(logp) * logp, axis=-1)

    def kl(self, other: Categorical):
        """KL(self || other)."""
        logp, logq = jax.nn.log_softmax(self.logits), jax.nn.log_softmax(other.logits)
        return jnp.sum(jnp.exp(logp) * (logp - logq), axis=-1)


@struct.dataclass
class Gaussian:
    """Diagonal Gaussian with a state-independent log std; the env clips the action."""

    mean: jax.Array  # [..., d]
    log_std: jax.Array  # [d]

    def sample(self, key):
        return self.mean + jnp.exp(self.log_std) * jax.random.normal(key, self.mean.shape)

    def mode(self):
        return self.mean

    def log_prob(self, action):
        z = (action - self.mean) / jnp.exp(self.log_std)
        return jnp.sum(-0.5 * z**2 - self.log_std - 0.5 * math.log(2 * math.pi), axis=-1)

    def entropy(self):
        return jnp.sum(jnp.broadcast_to(self.log_std + 0.5 * math.log(2 * math.pi * math.e), self.mean.shape), axis=-1)

    def kl(self, other: Gaussian):
        """KL(self || other)."""
        var, other_var = jnp.exp(2 * self.log_std), jnp.exp(2 * other.log_std)
        per_dim = other.log_std - self.log_std + (var + (self.mean - other.mean) ** 2) / (2 * other_var) - 0.5
        return jnp.sum(jnp.broadcast_to(per_dim, self.mean.shape), axis=-1)
