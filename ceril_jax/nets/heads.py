"""Actor and critic heads (two Dense(64) + tanh each, paper section 4.3) and projection."""

from __future__ import annotations

from collections.abc import Sequence

import flax.linen as nn

from ceril_jax.nets.distributions import Categorical, Gaussian
from ceril_jax.nets.layers import mlp, policy_init, value_init


class ActorCritic(nn.Module):
    action_size: int  # discrete: number of actions; continuous: action dimensions
    discrete: bool
    hidden: Sequence[int] = (64, 64)

    @nn.compact
    def __call__(self, features, critic_features=None):
        """(policy, value): both read `features`, or the critic reads `critic_features`
        where given (an asymmetric critic); `features=None` computes the value alone."""
        policy = None
        if features is not None:
            actor = mlp(features, self.hidden, nn.tanh, "actor")
            out = nn.Dense(self.action_size, kernel_init=policy_init, name="actor_out")(actor)
            if self.discrete:
                policy = Categorical(logits=out)
            else:
                policy = Gaussian(mean=out, log_std=self.param("log_std", nn.initializers.zeros, (self.action_size,)))
        critic = mlp(features if critic_features is None else critic_features, self.hidden, nn.tanh, "critic")
        value = nn.Dense(1, kernel_init=value_init, name="critic_out")(critic)[..., 0]
        return policy, value


class Projection(nn.Module):
    """One Linear layer from features to the physics state mu (the bootstrap loss)."""

    state_size: int

    @nn.compact
    def __call__(self, features):
        return nn.Dense(self.state_size, name="projection")(features)
