"""brax's env interface (`brax.envs.base`'s `State`, `Env` and `Wrapper`), field for field
and method for method, without importing brax: `brax.base` imports MuJoCo and MJX, which
take seconds to load and print that NVIDIA warp is missing. brax's own wrappers
(`brax.envs.wrappers.training.wrap`) run over these envs (tests/test_sim.py)."""

from __future__ import annotations

import abc
from typing import Any

import jax
from flax import struct


@struct.dataclass
class State:
    """An env's state for training and inference (brax's `State`)."""

    pipeline_state: Any
    obs: Any
    reward: jax.Array
    done: jax.Array
    metrics: dict[str, jax.Array] = struct.field(default_factory=dict)
    info: dict[str, Any] = struct.field(default_factory=dict)


class Env(abc.ABC):
    """brax's `Env`: `reset(rng) -> State`, `step(state, action) -> State`, the sizes and
    the backend."""

    @abc.abstractmethod
    def reset(self, rng: jax.Array) -> State:
        """An initial state."""

    @abc.abstractmethod
    def step(self, state: State, action: jax.Array) -> State:
        """One step of the env's dynamics."""

    @property
    @abc.abstractmethod
    def observation_size(self):
        """The observation's size."""

    @property
    @abc.abstractmethod
    def action_size(self) -> int:
        """The action's size."""

    @property
    @abc.abstractmethod
    def backend(self) -> str:
        """The physics backend's name."""

    @property
    def unwrapped(self) -> Env:
        return self


class Wrapper(Env):
    """brax's `Wrapper`: delegates to the wrapped env (attributes too)."""

    def __init__(self, env: Env):
        self.env = env

    def reset(self, rng: jax.Array) -> State:
        return self.env.reset(rng)

    def step(self, state: State, action: jax.Array) -> State:
        return self.env.step(state, action)

    @property
    def observation_size(self):
        return self.env.observation_size

    @property
    def action_size(self) -> int:
        return self.env.action_size

    @property
    def unwrapped(self) -> Env:
        return self.env.unwrapped

    @property
    def backend(self) -> str:
        return self.unwrapped.backend

    def __getattr__(self, name):
        if name == "__setstate__":
            raise AttributeError(name)
        return getattr(self.env, name)
