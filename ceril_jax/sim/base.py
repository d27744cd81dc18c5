"""The env contract (`FrameEnv`) and the sub-stepped base of every pure-JAX env.

An env is a brax `Env`: `reset(key) -> State`, `step(state, action) -> State`. One `step`
holds the action for `substeps` sub-steps of length dt / N (the paper's continuous-time
rollout, section 3.1), renders a frame after every sub-step and returns all N of them.
`SubsteppedEnv`'s subclasses supply only the physics of one sub-step, the reward
density, the termination test and the drawing; sub-stepping, time limits, masking and
rendering live there once. The gymnasium bridge (`gym_bridge.GymBridge`) keeps the same
contract with a host emulator behind it.
"""

from __future__ import annotations

import abc
import dataclasses
from typing import Any, ClassVar

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from ceril_jax.sim import render as R
from ceril_jax.sim.env_api import Env, State

OBS_KINDS = ("pixels", "state")


@dataclasses.dataclass(frozen=True)
class Disturbance:
    """Impulses at random times, to see how a policy reacts: `rate` impulses per simulated
    second on average (MountainCar: per time unit; each sub-step holds one with
    probability rate x dt / N, a Poisson process in the limit), each adding `magnitude`
    times a random sign to the velocity component `target` of q (one of the env's
    `DISTURBANCE_TARGETS`; empty: its first). Drawn from the episode's key (`reset`), so
    a seed reproduces them; rate 0 (the default) leaves the env as it is."""

    rate: float = 0.0
    magnitude: float = 0.0
    target: str = ""

    @property
    def active(self) -> bool:
        return self.rate > 0 and self.magnitude != 0


@struct.dataclass
class PhysicsState:
    """`State.pipeline_state`: everything brax's auto-reset must put back at reset."""

    q: jax.Array  # internal state, gymnasium's `env.unwrapped.state` layout
    substep: jax.Array  # int32: sub-steps integrated since reset (simulated clock)
    terminated: jax.Array  # bool: the episode ended; further steps integrate nothing


class FrameEnv(Env, abc.ABC):
    """What the event camera, the trainer and the pictures read of an env: N frames (or
    mu) per decision, brax's auto-reset through `restart`, and in `State.info` the keys
    `step_info` writes (episode time and clock, termination and truncation, mu, and per
    frame its time, clock, validity, reward and mu)."""

    # The pure-JAX envs step on the device; the gymnasium bridge steps on the host (its
    # frames cannot be re-rendered from mu, and its evaluation needs envs of its own).
    host_backed: ClassVar[bool] = False

    name: str
    substeps: int  # N: sub-steps (frames) per decision
    obs_kind: str  # "pixels" or "state" (mu)
    viewport: R.Viewport
    discrete: bool
    num_actions: int = 0  # discrete envs: the count
    max_steps: int  # decisions per episode at most (the time limit)

    @abc.abstractmethod
    def step(self, state: State, action: jax.Array, params=None, num_substeps=None) -> State:
        """Hold `action` for N sub-steps, or for the first `num_substeps` (1..N)."""

    @abc.abstractmethod
    def restart(self, state: State, rng: jax.Array) -> State:
        """The first state of the episode after the one that ended in `state`."""

    @property
    @abc.abstractmethod
    def state_size(self) -> int:
        """Size of the physics state mu (the projection target)."""

    @property
    @abc.abstractmethod
    def substep_dt(self) -> float:
        """Simulated time of one sub-step."""

    @property
    @abc.abstractmethod
    def time_limit(self) -> float:
        """Episode time limit in simulated time."""

    def action_limit(self) -> float:
        """Continuous actions are clipped to [-limit, limit] (pictures scale the bar to it)."""
        return 1.0

    @property
    def observation_size(self):
        return self.state_size if self.obs_kind == "state" else self.frame_shape

    @property
    def frame_shape(self) -> tuple[int, ...]:
        vp = self.viewport
        return (self.substeps, vp.height, vp.width) + ((3,) if vp.rgb else ())


class SubsteppedEnv(FrameEnv):
    """Base class of the pure-JAX classic-control envs.

    Class attributes a subclass sets: `name`, `dt` (simulated seconds per gymnasium step;
    MountainCar uses one time unit per step), `max_steps` (gymnasium's TimeLimit),
    `discrete`, `num_actions` (discrete envs), `screen` (gymnasium's surface size) and
    `default_resolution`.
    """

    name: ClassVar[str]
    dt: ClassVar[float]
    max_steps: ClassVar[int]
    discrete: ClassVar[bool]
    num_actions: ClassVar[int] = 0
    screen: ClassVar[tuple[int, int]]
    default_resolution: ClassVar[tuple[int, int]] = (64, 64)
    params_cls: ClassVar[type]
    # The components of q an impulse (`Disturbance`) may kick, by name; the first is the default.
    DISTURBANCE_TARGETS: ClassVar[dict[str, int]]

    def __init__(
        self,
        substeps: int = 5,
        resolution: int | tuple[int, int] | None = None,
        obs: str = "pixels",
        rgb: bool = False,
        crop: tuple[float, float, float, float] = (0.0, 1.0, 0.0, 1.0),
        params: Any = None,
        disturbance: Disturbance | None = None,
    ):
        self.disturbance = disturbance if disturbance is not None and disturbance.active else None
        if self.disturbance is not None:
            target = self.disturbance.target or next(iter(self.DISTURBANCE_TARGETS))
            self._kicked = self.DISTURBANCE_TARGETS[target]
        self.substeps = substeps
        self.obs_kind = obs
        height, width = resolution if resolution is not None else self.default_resolution
        self.viewport = R.Viewport(int(height), int(width), self.screen, tuple(crop), rgb)
        self.params = params if params is not None else self.params_cls()
        self._grid = self.viewport.grid()
        self._background, self._foreground = self._static_layers()

    def q_from_physics(self, mu: jax.Array) -> jax.Array:
        """The internal state q that `physics_vector` maps to `mu` (to re-render frames)."""
        return mu

    # ------------------------------------------------------------------ subclass API
    @abc.abstractmethod
    def sample_initial(self, key: jax.Array, params) -> jax.Array:
        """Gymnasium's reset distribution for the internal state q."""

    @abc.abstractmethod
    def advance(self, q: jax.Array, action: jax.Array, params, fraction: float) -> jax.Array:
        """Integrate one sub-step covering `fraction` of a gymnasium step."""

    @abc.abstractmethod
    def reward_rate(self, q: jax.Array, action: jax.Array, params) -> jax.Array:
        """Reward density per gymnasium step, at the state before the sub-step."""

    @abc.abstractmethod
    def is_terminal(self, q: jax.Array, params) -> jax.Array:
        """Gymnasium's termination condition."""

    @abc.abstractmethod
    def physics_vector(self, q: jax.Array) -> jax.Array:
        """The paper's physics state mu."""

    @abc.abstractmethod
    def dynamic_layers(self, q: jax.Array, params, sx, sy, px) -> list:
        """[(coverage [H, W], colour [C])] of the moving shapes, back to front."""

    def background_layers(self, sx, sy, px) -> list:
        """Static shapes drawn under the moving ones (computed once)."""
        return []

    def foreground_layers(self, sx, sy, px) -> list:
        """Static shapes drawn over the moving ones (computed once)."""
        return []

    def prepare_action(self, action: jax.Array, params) -> jax.Array:
        return jnp.asarray(action)

    # ------------------------------------------------------------------ rendering
    def _static_layers(self):
        vp = self.viewport
        sx, sy, px = self._grid
        white = np.broadcast_to(R.colour(R.WHITE, vp), (vp.height, vp.width, vp.channels))
        background = R.Overlay.build(vp, self.background_layers(sx, sy, px)).apply(white)
        return np.asarray(background, np.float32), R.Overlay.build(vp, self.foreground_layers(sx, sy, px))

    def render(self, q: jax.Array, params=None) -> jax.Array:
        """One frame of internal state q: [H, W] grey (or [H, W, 3] RGB) in [0, 1]."""
        params = self.params if params is None else params
        sx, sy, px = self._grid
        image = jnp.asarray(self._background)
        for alpha, rgb in self.dynamic_layers(q, params, sx, sy, px):
            image = R.over(image, alpha, rgb)
        return R.finish(self._foreground.apply(image), self.viewport)

    # ------------------------------------------------------------------ brax contract
    @property
    def state_size(self) -> int:
        return int(self.physics_vector(self.sample_initial(jax.random.PRNGKey(0), self.params)).shape[-1])

    @property
    def action_size(self) -> int:
        """Continuous: the action vector's size. Discrete: the number of actions."""
        return self.num_actions if self.discrete else 1

    @property
    def backend(self) -> str:
        return "jax"

    @property
    def substep_dt(self) -> float:
        return self.dt / self.substeps

    @property
    def time_limit(self) -> float:
        """Episode time limit in simulated seconds (time units for MountainCar)."""
        return self.max_steps * self.dt

    def reset(self, rng: jax.Array, params=None) -> State:
        params = self.params if params is None else params
        if self.disturbance is None:
            return self.reset_to(self.sample_initial(rng, params), params)
        rng, k_disturb = jax.random.split(rng)
        return self.reset_to(self.sample_initial(rng, params), params, k_disturb)

    def restart(self, state: State, rng: jax.Array) -> State:
        """The first state of the episode after the one that ended in `state` (brax's
        auto-reset). Here a fresh reset; the host bridge reuses the host's own."""
        return self.reset(rng)

    def reset_to(self, q: jax.Array, params=None, disturbance_key: jax.Array | None = None) -> State:
        """Start an episode from internal state q (gymnasium's `unwrapped.state` layout);
        with a `Disturbance`, its impulses drawn from `disturbance_key` (default key 0)."""
        params = self.params if params is None else params
        q = jnp.asarray(q, jnp.float32)
        ps = PhysicsState(q=q, substep=jnp.int32(0), terminated=jnp.bool_(False))
        n = self.substeps
        mu = self.physics_vector(q)
        qs = jnp.broadcast_to(q, (n,) + q.shape)
        info = self._info(ps, qs, jnp.zeros(n), jnp.ones(n, bool), jnp.zeros(n, jnp.int32), truncated=jnp.bool_(False))
        if self.disturbance is not None:
            key = jax.random.PRNGKey(0) if disturbance_key is None else disturbance_key
            key, first = jax.random.split(key)
            info.update(
                disturbance_key=key,
                next_impulse=self._impulse_gap(first),
                frame_impulse=jnp.zeros(n, jnp.float32),
            )
        return State(
            pipeline_state=ps,
            obs=self._observe(qs, mu, params),
            reward=jnp.float32(0.0),
            done=jnp.float32(0.0),
            metrics={},
            info=info,
        )

    def step(self, state: State, action: jax.Array, params=None, num_substeps=None, frames=None) -> State:
        """Hold `action` for N sub-steps, or for the first `num_substeps` (traced int,
        1..N) of them: an irregular decision interval, the rest of the frames repeating
        the last one and marked invalid. Shapes never change. `frames`: the N frames of
        the whole step from the same state and action (a look-ahead), reused instead of
        rendering again: the step's frames are their first `num_substeps`, the last one
        repeated (the frames the render would give)."""
        params = self.params if params is None else params
        action = self.prepare_action(action, params)
        ps: PhysicsState = state.pipeline_state
        n = self.substeps
        limit = self.max_steps * n  # the time limit, counted in sub-steps
        active = n if num_substeps is None else num_substeps
        disturbed = self.disturbance is not None
        schedule = (state.info["disturbance_key"], state.info["next_impulse"]) if disturbed else ()

        def substep(carry, index):
            carry, schedule = carry
            alive = ~carry.terminated & (carry.substep < limit) & (index < active)
            q, impulse = carry.q, jnp.float32(0.0)
            if disturbed:  # an impulse due at this sub-step's start kicks q before it is integrated
                q, impulse, schedule = self._kick(q, alive & (carry.substep >= schedule[1]), carry.substep, schedule)
            q_next = self.advance(q, action, params, 1.0 / n)
            # Reward density times the sub-step's duration: N of them sum to the step reward.
            reward = jnp.where(alive, self.reward_rate(q, action, params) / n, 0.0)
            q = jnp.where(alive, q_next, carry.q)
            count = carry.substep + alive.astype(jnp.int32)
            terminated = carry.terminated | (alive & self.is_terminal(q, params))
            new = PhysicsState(q=q, substep=count, terminated=terminated)
            return (new, schedule), (q, reward, alive, count, impulse)

        (ps, schedule), (qs, rewards, valid, counts, impulses) = jax.lax.scan(substep, (ps, schedule), jnp.arange(n))
        # As gymnasium's TimeLimit: truncated whenever the limit is reached, even on the
        # step that also terminates (a terminated episode is never bootstrapped anyway).
        truncated = ps.substep >= limit
        mu = self.physics_vector(ps.q)
        info = self._info(ps, qs, rewards, valid, counts, truncated)
        if disturbed:
            info.update(disturbance_key=schedule[0], next_impulse=schedule[1], frame_impulse=impulses)
        if frames is None or self.obs_kind == "state":
            obs = self._observe(qs, mu, params)
        else:
            obs = frames[jnp.minimum(jnp.arange(n), active - 1)]
        return state.replace(
            pipeline_state=ps,
            obs=obs,
            reward=jnp.sum(rewards),
            done=(ps.terminated | truncated).astype(jnp.float32),
            # Keep keys that wrappers put in info (brax's EpisodeWrapper does).
            info={**state.info, **info},
        )

    def _impulse_gap(self, key: jax.Array, after=0) -> jax.Array:
        """The sub-step count at which the impulse after sub-step `after` falls: each
        sub-step holds one with probability rate x (dt / N) (at most 1), so the gaps are
        geometric and the count over a time T is rate x T on average."""
        p = min(1.0, self.disturbance.rate * self.substep_dt)
        return after + jax.random.geometric(key, p).astype(jnp.int32)

    def _kick(self, q, due, clock, schedule):
        """q with the impulse applied where `due`, the signed size applied (0 where not),
        and the schedule drawn on past it."""
        key, next_impulse = schedule
        key, k_sign, k_gap = jax.random.split(key, 3)
        size = jnp.where(jax.random.bernoulli(k_sign), 1.0, -1.0) * self.disturbance.magnitude
        impulse = jnp.where(due, size, 0.0).astype(jnp.float32)
        q = q.at[self._kicked].add(impulse)
        schedule = (
            jnp.where(due, key, schedule[0]),
            jnp.where(due, self._impulse_gap(k_gap, clock), next_impulse),
        )
        return q, impulse, schedule

    def _observe(self, qs, mu, params):
        if self.obs_kind == "state":
            return mu
        return jax.vmap(lambda q: self.render(q, params))(qs)

    def _info(self, ps: PhysicsState, qs, rewards, valid, counts, truncated) -> dict:
        frame_physics = jax.vmap(self.physics_vector)(qs)
        return step_info(
            ps, truncated, self.physics_vector(ps.q), counts, valid, rewards, frame_physics, self.substep_dt
        )


def step_info(ps, truncated, physics, counts, valid, rewards, frame_physics, substep_dt: float) -> dict:
    """The `info` of every sub-stepped env, pure-JAX or host-bridged. `ps` carries the
    episode clock `substep` and `terminated`; `counts` [N] is each frame's clock."""
    return {
        "time": ps.substep.astype(jnp.float32) * substep_dt,
        "substep": ps.substep,
        "terminated": ps.terminated,
        "truncated": truncated,
        "physics": physics,
        # Per frame: its timestamp, whether it was integrated (false once the episode
        # ended mid-step: the frame repeats the last one), reward and physics state.
        "frame_time": counts.astype(jnp.float32) * substep_dt,
        "frame_substep": counts,
        "frame_valid": valid,
        "substep_reward": rewards.astype(jnp.float32),
        "frame_physics": frame_physics,
    }
