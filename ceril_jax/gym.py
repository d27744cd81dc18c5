"""gymnasium envs backed by the jitted JAX envs and their on-device event camera.

    import gymnasium as gym
    import ceril_jax.gym  # registers the ids below

    env = gym.make("ceril_jax/CartPole-v1", obs="events")
    envs = gym.make_vec("ceril_jax/CartPole-v1", num_envs=64, obs="event_frame")

(or `gym.make("ceril_jax.gym:ceril_jax/CartPole-v1")`, which imports this module itself).
Ids: `ceril_jax/CartPole-v1`, `ceril_jax/Pendulum-v1`, `ceril_jax/MountainCar-v0`, the
physics of gymnasium's envs of the same names (tests/test_sim.py).

`obs` is one of
- `state`: the physics state, gymnasium's observation (float32);
- `pixels`: the step's N grey frames, uint8 [N, H, W]; `rgb`: uint8 [N, H, W, 3];
- `events`: the count volume of the step's N sub-step intervals, uint8 [N, H, W, 2]
  (channel 0 ON, 1 OFF; counts above 255 saturate);
- `event_frame`: its sum over the intervals (the paper's eq. 10), uint8 [H, W, 2].

Every sim option (`substeps`, `resolution`, `crop`; impulses at random times with
`disturbance_rate`, `disturbance_magnitude`, `disturbance_target`, `sim.Disturbance`'s
fields) and every `EventConfig` field (`threshold_pos`, `shot_noise_rate`, ...) is a
keyword argument; `event_list=C` puts the step's events, at most C of them, in
`info["events"]` (an `Events`: `.to_tonic()`).

`CerilVectorEnv` steps all its envs in one jitted, vmapped call (numpy in, numpy out) and
resets an env on the step after its episode ended, as gymnasium's own vector envs do
(`AutoresetMode.NEXT_STEP`). `info` carries the physics state (`physics`), the event
counts (`n_events`, `substep_events`), the clock (`time`) and, on request, the events.
"""

from __future__ import annotations

import dataclasses
import functools
from functools import partial
from typing import Any

import gymnasium
import jax
import jax.numpy as jnp
import numpy as np
from gymnasium.vector import AutoresetMode, VectorEnv
from gymnasium.vector.utils import batch_space

from ceril_jax import events as ev
from ceril_jax import sim
from ceril_jax.events import representations as rep

# gymnasium id -> the pure-JAX env
ENV_IDS = {"CartPole-v1": "cartpole", "Pendulum-v1": "pendulum", "MountainCar-v0": "mountaincar"}
NAMESPACE = "ceril_jax"
OBS = ("state", "pixels", "rgb", "events", "event_frame")
SIM_OPTIONS = ("substeps", "resolution", "crop")
EVENT_OPTIONS = tuple(f.name for f in dataclasses.fields(ev.EventConfig))
DISTURBANCE_OPTIONS = ("disturbance_rate", "disturbance_magnitude", "disturbance_target")  # sim.Disturbance's fields
OPTIONS = ("obs", *SIM_OPTIONS, *DISTURBANCE_OPTIONS, *EVENT_OPTIONS, "event_list")
INFO_KEYS = ("physics", "time", "n_events", "substep_events", "frame_impulse")  # numpy per step (`events` on request)


@dataclasses.dataclass(frozen=True)
class Spec:
    """One env as the gymnasium classes see it: the JAX env (sub-stepped, perhaps under
    the event camera) and how its observation becomes numpy."""

    env: Any  # a sim env or an `events.EventEnv`
    base: Any  # the sim env under it
    obs: str
    event_list: int
    observation_space: gymnasium.spaces.Box
    action_space: gymnasium.spaces.Space


def build(env: str, **options) -> Spec:
    """The JAX env of one of `ENV_IDS`' envs (or its short name) and its spaces; a bad
    option is a `ValueError` naming it, before anything compiles."""
    name = ENV_IDS.get(env, env)
    if name not in sim.REGISTRY:
        raise ValueError(f"env={env!r} is invalid: allowed values are {sorted(ENV_IDS)}")
    unknown = sorted(set(options) - set(OPTIONS))
    if unknown:
        raise ValueError(f"unknown option(s) {unknown} for ceril_jax/{env}: allowed options are {list(OPTIONS)}")
    obs = options.get("obs", "state")
    if obs not in OBS:
        raise ValueError(f"obs={obs!r} is invalid: allowed values are {list(OBS)}")
    capacity = options.get("event_list", 0)
    if isinstance(capacity, bool) or not isinstance(capacity, int) or capacity < 0:
        raise ValueError(f"event_list={capacity!r} is invalid: allowed values are integers >= 0")
    if capacity and obs not in ("events", "event_frame"):
        raise ValueError(f"event_list={capacity!r} needs obs='events' or 'event_frame' (obs={obs!r})")
    sim_options = {k: options[k] for k in SIM_OPTIONS if options.get(k) is not None}
    sim_options.update(obs="state" if obs == "state" else "pixels", rgb=obs == "rgb")
    disturbance = {k.removeprefix("disturbance_"): options[k] for k in DISTURBANCE_OPTIONS if k in options}
    if disturbance:
        sim_options["disturbance"] = sim.Disturbance(**disturbance)
    base = sim.make(name, **sim_options)
    event_options = {k: options[k] for k in EVENT_OPTIONS if k in options}
    if event_options and obs not in ("events", "event_frame"):
        raise ValueError(f"{sorted(event_options)} need obs='events' or 'event_frame' (obs={obs!r})")
    jax_env = base
    if obs in ("events", "event_frame"):
        jax_env = ev.wrap(base, ev.EventConfig(**event_options), capacity=capacity, keep_frames=True)
    n, vp = base.substeps, base.viewport
    shapes = {
        "state": (base.state_size,),
        "pixels": (n, vp.height, vp.width),
        "rgb": (n, vp.height, vp.width, 3),
        "events": (n, vp.height, vp.width, 2),
        "event_frame": (vp.height, vp.width, 2),
    }
    if obs == "state":
        observation_space = gymnasium.spaces.Box(-np.inf, np.inf, shapes[obs], np.float32)
    else:
        observation_space = gymnasium.spaces.Box(0, 255, shapes[obs], np.uint8)
    if base.discrete:
        action_space = gymnasium.spaces.Discrete(base.num_actions)
    else:
        limit = base.action_limit()
        action_space = gymnasium.spaces.Box(-limit, limit, (base.action_size,), np.float32)
    return Spec(jax_env, base, obs, capacity, observation_space, action_space)


def _observation(spec: Spec, state) -> jax.Array:
    """The observation `spec.obs` of one env's JAX state, in its space's dtype."""
    if spec.obs == "state":
        return state.obs.astype(jnp.float32)
    if spec.obs in ("pixels", "rgb"):
        return jnp.round(state.obs * 255.0).astype(jnp.uint8)
    volume = state.obs if spec.obs == "events" else rep.event_frame(state.obs)
    return jnp.minimum(volume, 255.0).astype(jnp.uint8)


def _frame(spec: Spec, state) -> jax.Array:
    """The step's last grey (or RGB) frame in [0, 1], for `render`."""
    if spec.obs == "state":
        return spec.base.render(spec.base.q_from_physics(state.info["physics"]))
    return (state.info["frames"] if spec.obs in ("events", "event_frame") else state.obs)[-1]


def _outputs(spec: Spec, state) -> dict:
    """What one step returns of a JAX state: observation, reward, the two done flags, info."""
    info = {k: state.info[k] for k in INFO_KEYS if k in state.info}
    if spec.event_list:
        info["events"] = state.info["events"]
    return dict(
        obs=_observation(spec, state),
        reward=state.reward.astype(jnp.float32),
        terminated=state.info["terminated"],
        truncated=state.info["truncated"],  # also on a terminating step, as gymnasium's TimeLimit
        info=info,
    )


def _reset_to(spec: Spec, q, key) -> Any:
    """A JAX state starting from internal state q (gymnasium's `unwrapped.state` layout);
    `key` seeds its event camera (its noise, its per-pixel thresholds), as a reset's does."""
    state = spec.base.reset_to(q)
    if spec.env is spec.base:
        return state
    return spec.env._start(state, key)


def _rgb_array(frame) -> jax.Array:
    """A frame in [0, 1] as gymnasium's `rgb_array`: uint8 [..., H, W, 3]."""
    frame = jnp.round(frame * 255.0).astype(jnp.uint8)
    return frame if frame.shape[-1] == 3 else jnp.repeat(frame[..., None], 3, axis=-1)


def _numpy_info(info: dict) -> dict:
    return {k: (v if k == "events" else np.asarray(v)) for k, v in info.items()}


def _hashable(options: dict) -> tuple:
    """`options` as a cache key (lists and arrays as tuples)."""
    return tuple(
        sorted((k, tuple(np.ravel(v).tolist()) if isinstance(v, (list, np.ndarray)) else v) for k, v in options.items())
    )


@functools.lru_cache(maxsize=64)
def _single_env(env: str, options: tuple):
    """The spec and jitted functions of one env's settings, shared by every `CerilEnv` of
    them: SB3's and gymnasium's vectors of single envs compile once, not once per env."""
    spec = build(env, **dict(options))
    return (
        spec,
        jax.jit(lambda key: _with_outputs(spec, spec.env.reset(key))),
        jax.jit(lambda state, action: _with_outputs(spec, spec.env.step(state, action))),
        jax.jit(lambda q, key: _with_outputs(spec, _reset_to(spec, q, key))),
        jax.jit(lambda state: _rgb_array(_frame(spec, state))),
    )


class CerilEnv(gymnasium.Env):
    """One jitted JAX env behind gymnasium's `Env` API (no auto-reset: call `reset`)."""

    metadata = {"render_modes": ["rgb_array"], "render_fps": 50}

    def __init__(self, env: str = "CartPole-v1", render_mode: str | None = None, **options):
        if render_mode not in (None, "rgb_array"):
            raise ValueError(f"render_mode={render_mode!r} is invalid: allowed values are None or 'rgb_array'")
        self.spec_, self._reset, self._step, self._start, self._render = _single_env(env, _hashable(options))
        self.observation_space = self.spec_.observation_space
        self.action_space = self.spec_.action_space
        self.render_mode = render_mode
        self.metadata = {**self.metadata, "render_fps": round(1.0 / self.spec_.base.dt)}
        self._key = jax.random.PRNGKey(0)
        self._state = None

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        """A new episode; `options={"state": q}` starts it from internal state q."""
        super().reset(seed=seed)
        if seed is not None:
            self._key = jax.random.PRNGKey(seed)
        self._key, key = jax.random.split(self._key)
        if options and "state" in options:
            result = self._start(jnp.asarray(options["state"], jnp.float32), key)
        else:
            result = self._reset(key)
        self._state, out = result
        return np.asarray(out["obs"]), _numpy_info(out["info"])

    def step(self, action):
        if self._state is None:
            raise RuntimeError("call reset() before step()")
        self._state, out = self._step(self._state, jnp.asarray(action))
        return (
            np.asarray(out["obs"]),
            float(out["reward"]),
            bool(out["terminated"]),
            bool(out["truncated"]),
            _numpy_info(out["info"]),
        )

    def render(self):
        if self.render_mode != "rgb_array" or self._state is None:
            return None
        return np.asarray(self._render(self._state))


class CerilVectorEnv(VectorEnv):
    """`num_envs` JAX envs stepped in one jitted, vmapped call; an env whose episode ended
    is reset on the next step (its action ignored, reward 0, done flags false), as
    gymnasium's vector envs do with `AutoresetMode.NEXT_STEP`."""

    metadata = {"render_modes": ["rgb_array"], "autoreset_mode": AutoresetMode.NEXT_STEP}

    def __init__(self, env: str = "CartPole-v1", num_envs: int = 1, render_mode: str | None = None, **options):
        if isinstance(num_envs, bool) or not isinstance(num_envs, int) or num_envs < 1:
            raise ValueError(f"num_envs={num_envs!r} is invalid: allowed values are integers >= 1")
        if render_mode not in (None, "rgb_array"):
            raise ValueError(f"render_mode={render_mode!r} is invalid: allowed values are None or 'rgb_array'")
        self.spec_ = spec = build(env, **options)
        self.num_envs = num_envs
        self.render_mode = render_mode
        self.single_observation_space = spec.observation_space
        self.single_action_space = spec.action_space
        self.observation_space = batch_space(spec.observation_space, num_envs)
        self.action_space = batch_space(spec.action_space, num_envs)
        self._step = jax.jit(partial(_vector_step, spec))
        self._reset = jax.jit(partial(_vector_reset, spec, num_envs))
        self._reset_to = jax.jit(partial(_vector_reset_to, spec))
        self._render = jax.jit(jax.vmap(lambda state: _rgb_array(_frame(spec, state))))
        self._key = jax.random.PRNGKey(0)
        self._state = None

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        """Every env anew (from `seed`: the same seed, the same episodes);
        `options={"state": q}` starts them from internal states q [num_envs, ...]."""
        super().reset(seed=seed)
        if seed is not None:
            self._key = jax.random.PRNGKey(seed)
        self._key, key, k_start = jax.random.split(self._key, 3)
        self._state, out = self._reset(key)
        if options and "state" in options:
            mask = jnp.ones(self.num_envs, bool)
            self._state, out = self._reset_to(self._state, self._q(options["state"]), mask, k_start)
        self._done = np.zeros(self.num_envs, bool)
        return np.asarray(out["obs"]), _numpy_info(out["info"])

    def reset_to(self, q, mask) -> np.ndarray:
        """Start the episodes of the envs where `mask` [num_envs] is true from internal
        states q [num_envs, ...] (the others go on); their new observations [num_envs, ...]."""
        mask = np.asarray(mask, bool)
        self._key, key = jax.random.split(self._key)
        self._state, out = self._reset_to(self._state, self._q(q), jnp.asarray(mask), key)
        self._done = self._done & ~mask
        return np.asarray(out["obs"])

    def _q(self, q):
        return jnp.asarray(np.broadcast_to(np.asarray(q, np.float32), (self.num_envs, np.shape(q)[-1])))

    def step(self, actions):
        if self._state is None:
            raise RuntimeError("call reset() before step()")
        self._key, key = jax.random.split(self._key)
        actions = jnp.asarray(np.asarray(actions)).reshape((self.num_envs,) + self.single_action_space.shape)
        self._state, out = self._step(self._state, actions, jnp.asarray(self._done), key)
        terminated, truncated = np.asarray(out["terminated"]), np.asarray(out["truncated"])
        self._done = terminated | truncated
        return np.asarray(out["obs"]), np.asarray(out["reward"]), terminated, truncated, _numpy_info(out["info"])

    def render(self):
        """The last frame of every env, uint8 [num_envs, H, W, 3]."""
        if self.render_mode != "rgb_array" or self._state is None:
            return None
        return np.asarray(self._render(self._state))


def _with_outputs(spec: Spec, state):
    return state, _outputs(spec, state)


def _vector_reset(spec: Spec, num_envs: int, key):
    states = jax.vmap(spec.env.reset)(jax.random.split(key, num_envs))
    return states, jax.vmap(partial(_outputs, spec))(states)


def _vector_reset_to(spec: Spec, states, q, mask, key):
    keys = jax.random.split(key, mask.shape[0])
    states = _where(mask, jax.vmap(partial(_reset_to, spec))(q, keys), states)
    return states, jax.vmap(partial(_outputs, spec))(states)


def _vector_step(spec: Spec, states, actions, needs_reset, key):
    """One step of every env; the envs whose episode ended at the last step are reset
    instead (the resets computed only when some env needs one)."""
    stepped = jax.vmap(spec.env.step)(states, actions)
    keys = jax.random.split(key, needs_reset.shape[0])
    fresh = jax.lax.cond(jnp.any(needs_reset), lambda: jax.vmap(spec.env.reset)(keys), lambda: stepped)
    states = _where(needs_reset, fresh, stepped)
    return states, jax.vmap(partial(_outputs, spec))(states)


def _where(mask, a, b):
    """Per env (the leading axis): a where `mask`, else b."""
    return jax.tree.map(lambda x, y: jnp.where(mask.reshape((-1,) + (1,) * (x.ndim - 1)), x, y), a, b)


def register_envs() -> None:
    """Register `ceril_jax/<id>` for every id of `ENV_IDS` with gymnasium (single and
    vector entry points); a second call changes nothing."""
    for env_id in ENV_IDS:
        full = f"{NAMESPACE}/{env_id}"
        if full in gymnasium.registry:
            continue
        gymnasium.register(
            id=full,
            entry_point=f"{__name__}:CerilEnv",
            vector_entry_point=f"{__name__}:CerilVectorEnv",
            kwargs={"env": env_id},
            disable_env_checker=True,  # check_env passes (tests/test_gym.py); the passive checker copies arrays each step
        )


register_envs()
