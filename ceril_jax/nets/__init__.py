"""Networks: EDeC / EDeNN, the baselines, actor-critic and projection heads, a registry.

`make_model(name, ...)` returns a `ModelSpec` whose `module` is an `Agent` (flax linen):
`agent.apply(params, obs, carry, reset) -> AgentOutput`. Models: `ceril` (EDeNN on the
event count volume), `naturecnn` (RGB frames), `naturecnn_e` (2-channel event frames),
`snn` (LIF convs on the count volume), `state` (MLP heads on the physics state mu).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import flax.linen as nn
import jax
import jax.numpy as jnp
from flax import struct

from ceril_jax.nets.baselines import SNN, NatureCNN, lif, spike
from ceril_jax.nets.distributions import Categorical, Gaussian
from ceril_jax.nets.edec import EDeC, EDeNN, decay_recurrence, reset_carry
from ceril_jax.nets.heads import ActorCritic, Projection
from ceril_jax.nets.layers import SPARSE_BLOCKS
from ceril_jax.registry import CRITIC_INPUTS, HEAD_INPUTS, MODELS, ModelInfo

# Derived from the registry (ceril_jax/registry.py), kept for the library's users.
MODEL_INPUTS = {name: info.input for name, info in MODELS.items()}
ENCODER_OPTIONS = {name: info.encoder_options for name, info in MODELS.items()}


@struct.dataclass
class AgentOutput:
    policy: Any  # Categorical or Gaussian
    value: jax.Array  # [B]
    projection: jax.Array  # [B, state_size]: the projection head's estimate of mu
    features: jax.Array  # [B, F]: the encoder's output (before any detach)
    head_input: jax.Array  # what the actor and critic read (before any detach): see Agent.head_input
    carry: Any  # the encoder's recurrent state for the next decision (() if none)


class Agent(nn.Module):
    encoder: nn.Module | None  # None: the observation (mu) is the feature vector
    heads: ActorCritic
    state_size: int
    recurrent: bool
    detach_encoder: bool
    # The heads read "features" (the encoder's, as in the paper), "projection" (the
    # projection head's estimate of mu: a few numbers whose meaning does not drift while
    # the encoder learns), or "both" (concatenated).
    head_input: str = "features"
    # The heads read the last `head_stack` decisions' projections (oldest first), as
    # frame stacking does for frames: from a few noisy angles they can take a velocity
    # by difference, and the encoder's slowly varying error cancels in it. The earlier
    # ones ride in the carry as (encoder carry, [B, head_stack - 1, state_size]).
    head_stack: int = 1
    # The critic reads what the actor reads ("heads"), or the true state mu ("state"),
    # given as `critic_state` in the units the trainer chooses: only training needs the
    # value, so acting still reads the observation alone (without `critic_state` the
    # value is that of a zero state, and meaningless).
    critic_input: str = "heads"

    @property
    def separate_encoder_update(self) -> bool:
        """The encoder learns from the projection loss alone, in its own epochs (the PPO
        epochs train only the heads)."""
        return self.detach_encoder and self.encoder is not None

    @nn.compact
    def __call__(self, obs, carry=(), reset=None, valid=None, starts=None, every: int = 0, critic_state=None):
        """One decision per batch entry; or, with `every` = N (EDeNN only), sequences of
        decisions of N bins each, `starts` marking episode starts: then only the
        projection at the end of each decision [B, K, state_size] is computed, with
        gradients through the recurrence across the sequence's decisions.
        `critic_state` [B, state_size]: what the critic reads with `critic_input="state"`."""
        # Event counts kept compact (the trainer's rollouts) go in as they are: every
        # encoder's first layer is a `Conv`, which gathers their blocks in that dtype or
        # converts them.
        history = None
        if self.head_stack > 1:
            carry, history = carry
        reset = jnp.zeros(obs.shape[0], bool) if reset is None else reset
        if self.encoder is None:
            features = obs
        elif self.recurrent:
            sequence = dict(starts=starts, every=every) if every else {}
            features, carry = self.encoder(obs, carry, reset, valid, **sequence)
        else:
            features = self.encoder(obs)
        projection = Projection(self.state_size, name="projection")(features)
        if every:
            carry = carry if history is None else (carry, history)
            return AgentOutput(
                policy=None, value=None, projection=projection, features=features, head_input=None, carry=carry
            )
        if self.head_input == "features":
            head_input = features
        elif self.head_input == "projection":
            head_input = projection
        else:
            head_input = jnp.concatenate([features, projection], axis=-1)
        if history is not None:
            # An episode's first decision fills the history with itself (as gymnasium's
            # FrameStack repeats the first observation), so no stale episode leaks in.
            history = jnp.where(reset[:, None, None], head_input[:, None], history)
            stacked = jnp.concatenate([history, head_input[:, None]], axis=1)
            carry = (carry, stacked[:, 1:])
            head_input = stacked.reshape(stacked.shape[0], -1)
        # The paper trains the encoder by the projection loss alone: policy and value
        # read inputs that carry no gradient back into it.
        heads_read = jax.lax.stop_gradient(head_input) if self.detach_encoder else head_input
        policy, value = self.heads(heads_read, self._critic_features(critic_state, obs.shape[0]))
        return AgentOutput(
            policy=policy, value=value, projection=projection, features=features, head_input=head_input, carry=carry
        )

    def _critic_features(self, critic_state, batch: int):
        """What the critic reads besides the heads' input: None (the heads' input, whatever
        `critic_state` holds), or the true state (zeros where none is given: acting)."""
        if self.critic_input == "heads":
            return None
        return jnp.zeros((batch, self.state_size)) if critic_state is None else critic_state

    def heads_only(self, head_input, critic_state=None):
        """Policy and value from a given head input (the trainer's cached-input PPO epochs)."""
        return self.heads(head_input, self._critic_features(critic_state, head_input.shape[0]))

    def state_value(self, critic_state):
        """The value of the true state alone (`critic_input="state"`): no encoder pass."""
        return self.heads(None, critic_state)[1]


@dataclass(frozen=True)
class ModelSpec:
    name: str
    input: str  # one of MODEL_INPUTS' values
    module: Agent
    obs_shape: tuple  # one env's observation, as `module` reads it (without batch)

    def initial_carry(self, batch: int):
        agent = self.module
        carry = agent.encoder.initial_carry(batch, self.obs_shape[1], self.obs_shape[2]) if agent.recurrent else ()
        if agent.head_stack > 1:
            carry = (carry, jnp.zeros((batch, agent.head_stack - 1, agent.state_size)))
        return carry

    def init(self, key, batch: int = 1):
        obs = jnp.zeros((batch,) + tuple(self.obs_shape))
        return self.module.init(key, obs, self.initial_carry(batch), jnp.zeros(batch, bool))


def make_model(
    name: str,
    *,
    obs_shape: tuple,
    action_size: int,
    discrete: bool,
    state_size: int,
    detach_encoder: bool | None = None,
    hidden: tuple = (64, 64),
    head_input: str = "features",
    head_stack: int = 1,
    critic_input: str = "heads",
    **encoder_options,
) -> ModelSpec:
    """Build a registered model. `obs_shape` is one env's input for that model (see
    `MODEL_INPUTS`); `detach_encoder` defaults to True for `ceril` (the paper) and False
    for the baselines, which learn end to end as in stable-baselines3."""
    if name not in MODEL_INPUTS:
        raise ValueError(f"model={name!r} is invalid: allowed values are {sorted(MODEL_INPUTS)}")
    if head_input not in HEAD_INPUTS:
        raise ValueError(f"head_input={head_input!r} is invalid: allowed values are {list(HEAD_INPUTS)}")
    if head_stack < 1 or (head_stack > 1 and head_input != "projection"):
        raise ValueError(f"head_stack={head_stack!r} is invalid: 1, or more with head_input='projection'")
    if critic_input not in CRITIC_INPUTS:
        raise ValueError(f"critic_input={critic_input!r} is invalid: allowed values are {list(CRITIC_INPUTS)}")
    unknown = sorted(set(encoder_options) - set(ENCODER_OPTIONS[name]))
    if unknown:
        raise ValueError(
            f"unknown option(s) {unknown} for model {name!r}: allowed options are {list(ENCODER_OPTIONS[name])}"
        )
    info = MODELS[name]
    if "sparse_blocks" in info.options:  # the models that read events (NatureCNN's default is dense, for RGB)
        encoder_options.setdefault("sparse_blocks", SPARSE_BLOCKS)
    encoder_cls = {"EDeNN": EDeNN, "NatureCNN": NatureCNN, "SNN": SNN}.get(info.encoder)
    encoder = (
        encoder_cls(**{k: tuple(v) if isinstance(v, list) else v for k, v in encoder_options.items()})
        if encoder_cls
        else None
    )
    agent = Agent(
        encoder=encoder,
        heads=ActorCritic(action_size, discrete, tuple(hidden)),
        state_size=state_size,
        recurrent=info.recurrent,
        detach_encoder=info.detached if detach_encoder is None else detach_encoder,
        head_input=head_input,
        head_stack=head_stack,
        critic_input=critic_input,
    )
    return ModelSpec(name=name, input=info.input, module=agent, obs_shape=tuple(obs_shape))


__all__ = [
    "make_model",
    "ModelSpec",
    "Agent",
    "AgentOutput",
    "MODEL_INPUTS",
    "MODELS",
    "ModelInfo",
    "HEAD_INPUTS",
    "CRITIC_INPUTS",
    "EDeC",
    "EDeNN",
    "NatureCNN",
    "SNN",
    "ActorCritic",
    "Projection",
    "Categorical",
    "Gaussian",
    "decay_recurrence",
    "reset_carry",
    "lif",
    "spike",
]
