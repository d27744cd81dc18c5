"""An env wrapper whose observations are the events of each step's N sub-step frames."""

from __future__ import annotations

import jax
import jax.numpy as jnp
from flax import struct

from ceril_jax.events import representations as rep
from ceril_jax.events import simulator as esim
from ceril_jax.events.timestamp import Timestamp
from ceril_jax.sim.base import FrameEnv
from ceril_jax.sim.env_api import State, Wrapper


@struct.dataclass
class EventPipelineState:
    env: object  # the wrapped env's pipeline state
    sim: esim.SimState
    frame: jax.Array  # the last frame [H, W], start of the next step's first interval
    substep: jax.Array  # its sub-step count (episode clock)


class EventEnv(Wrapper):
    """Each `step` returns the count volume [N, H, W, 2] of its N sub-step intervals as
    `obs` (channel 0 ON, 1 OFF), with `info["events"]` (a fixed-capacity `Events` list)
    when `capacity` > 0. The simulator state lives in `pipeline_state`, so it is reset
    with the env, also by brax's auto-reset; `info["physics"]` and the per-frame
    `info["frame_physics"]` of the wrapped env are kept, and with `keep_frames` the N
    grey frames too (`info["frames"]`). Timestamps are episode time.
    """

    def __init__(
        self,
        env: FrameEnv,
        config: esim.EventConfig = esim.EventConfig(),
        capacity: int = 0,
        keep_frames: bool = False,
    ):
        base = env.unwrapped
        if base.obs_kind != "pixels" or base.viewport.rgb:
            raise ValueError("EventEnv needs an env with grey pixel observations (obs='pixels', rgb=False)")
        if not isinstance(capacity, int) or capacity < 0:
            raise ValueError(f"capacity={capacity!r} is invalid: allowed values are integers >= 0")
        super().__init__(env)
        self.config = config
        self.capacity = capacity
        self.keep_frames = keep_frames

    @property
    def observation_size(self):
        vp = self.env.unwrapped.viewport
        return (self.env.unwrapped.substeps, vp.height, vp.width, 2)

    def _times(self, counts):
        return Timestamp.from_count(counts, self.env.unwrapped.substep_dt)

    def reset(self, rng: jax.Array) -> State:
        k_env, k_sim = jax.random.split(rng)
        return self._start(self.env.reset(k_env), k_sim)

    def restart(self, state: State, rng: jax.Array) -> State:
        """The first state of the episode after the one that ended in `state`."""
        k_env, k_sim = jax.random.split(rng)
        inner = state.replace(pipeline_state=state.pipeline_state.env)
        return self._start(self.env.restart(inner, k_env), k_sim)

    def _start(self, state: State, k_sim: jax.Array) -> State:
        """A fresh simulator on the first frame of an episode that starts in `state`."""
        frame = state.obs[-1]
        ps = EventPipelineState(
            env=state.pipeline_state,
            sim=esim.init(frame, self.config, k_sim),
            frame=frame,
            substep=state.info["substep"],
        )
        empty = rep.Crossings(*(jnp.zeros((state.obs.shape[0], self.config.groups) + frame.shape),) * 4)
        t = self._times(state.info["frame_substep"])
        info = {**state.info, **self._event_info(empty, t, t, state.obs)}
        return state.replace(pipeline_state=ps, obs=rep.count_volume(empty), info=info)

    def step(self, state: State, action: jax.Array, num_substeps=None, frames=None) -> State:
        """One decision (of `num_substeps` sub-steps; `frames`: see the env's `step`)."""
        ps: EventPipelineState = state.pipeline_state
        inner_state = state.replace(pipeline_state=ps.env)
        extra = {} if frames is None else {"frames": frames}  # (a host env takes no frames)
        inner = self.env.step(inner_state, action, num_substeps=num_substeps, **extra)
        frames = jnp.concatenate([ps.frame[None], inner.obs])
        times = self._times(jnp.concatenate([ps.substep[None], inner.info["frame_substep"]]))
        sim, crossed = esim.scan_crossings(ps.sim, frames, times, self.config)
        t0 = jax.tree.map(lambda x: x[:-1], times)
        t1 = jax.tree.map(lambda x: x[1:], times)
        new_ps = EventPipelineState(
            env=inner.pipeline_state, sim=sim, frame=inner.obs[-1], substep=inner.info["substep"]
        )
        return inner.replace(
            pipeline_state=new_ps,
            obs=rep.count_volume(crossed),
            info={**inner.info, **self._event_info(crossed, t0, t1, inner.obs)},
        )

    def step_triggered(self, state: State, action: jax.Array, min_events, min_substeps: int, max_substeps: int):
        """One decision held until the first sub-step by which `min_events` events have
        arrived since it began, within [min_substeps, max_substeps] (the event-triggered
        control), at the cost of one step: the whole step is rendered and its events
        computed once, the interval k chosen from them, and the step cut to its first k
        sub-steps (the physics integrated again, its frames reused). The result equals
        `step(state, action, num_substeps=k)`; -> (that state, k)."""
        ps: EventPipelineState = state.pipeline_state
        inner_state = state.replace(pipeline_state=ps.env)
        whole = self.env.step(inner_state, action)
        times = self._times(jnp.concatenate([ps.substep[None], whole.info["frame_substep"]]))
        frames = jnp.concatenate([ps.frame[None], whole.obs])
        reuse = esim.idle_intervals_are_identity(self.config)
        sims, crossed_all, per_interval = esim.scan_crossings(ps.sim, frames, times, self.config, keep_states=True)
        arrived = jnp.cumsum(jnp.sum(crossed_all.count, axis=(1, 2, 3))) >= min_events
        first = jnp.where(jnp.any(arrived), jnp.argmax(arrived) + 1, max_substeps)
        k = jnp.clip(first, min_substeps, max_substeps).astype(jnp.int32)
        if not reuse:  # noise draws in every interval: the cut step's events computed anew
            return self.step(state, action, num_substeps=k, frames=whole.obs), k
        inner = self.env.step(inner_state, action, num_substeps=k, frames=whole.obs)
        kept = (jnp.arange(frames.shape[0] - 1) < k).reshape((-1,) + (1,) * (crossed_all.count.ndim - 1))
        crossed = crossed_all.replace(count=jnp.where(kept, crossed_all.count, 0.0))
        sim = jax.tree.map(lambda x: x[k - 1], per_interval)
        cut_times = self._times(jnp.concatenate([ps.substep[None], inner.info["frame_substep"]]))
        t0 = jax.tree.map(lambda x: x[:-1], cut_times)
        t1 = jax.tree.map(lambda x: x[1:], cut_times)
        new_ps = EventPipelineState(
            env=inner.pipeline_state, sim=sim, frame=inner.obs[-1], substep=inner.info["substep"]
        )
        out = inner.replace(
            pipeline_state=new_ps,
            obs=rep.count_volume(crossed),
            info={**inner.info, **self._event_info(crossed, t0, t1, inner.obs)},
        )
        return out, k

    def _event_info(self, crossed, t0, t1, frames) -> dict:
        info = {"n_events": jnp.sum(crossed.count), "substep_events": jnp.sum(crossed.count, axis=(1, 2, 3))}
        if self.keep_frames:
            info["frames"] = frames
        if self.capacity:
            events = rep.event_list(crossed, t0, t1, self.capacity)
            info["events"] = events
            info["n_dropped"] = events.n_dropped
        return info


def wrap(
    env: FrameEnv, config: esim.EventConfig | None = None, capacity: int = 0, keep_frames: bool = False
) -> EventEnv:
    return EventEnv(env, config if config is not None else esim.EventConfig(), capacity, keep_frames)
