"""Any gymnasium env with `rgb_array` rendering, reached from jitted code on the host.

`make("gym:Acrobot-v1")` or `make("pong")` gives an env with the pure-JAX envs' contract
(brax-style `reset(key)` / `step(state, action, num_substeps=k)`, N frames per decision,
the same `info` keys), so the event wrapper, the networks and PPO stay on device while
the emulator runs on the host. One decision holds the action for N host steps (Atari:
emulator frames, with `frameskip=1`), renders every one, and returns them.

How state works: the host keeps a vector of B gymnasium envs, one per batch entry of a
`jax.vmap`ped reset (an unbatched call is B = 1). A reset call (re)seeds the whole vector,
like gymnasium's vector `reset(seed=...)`; `step` steps each env for its own number of
frames. Episodes that end are reset on the host at once, without a new seed: the env's own generator, seeded
by the last `reset` call, goes on, as in gymnasium's vector envs (same-step auto-reset); the first frame of the new episode comes back in `info`, and
`restart(state, key)` builds the next episode's state from it without another host call
(brax's auto-reset keeps working). The JAX side carries only the episode clock: the
emulator's state cannot be copied or replayed, so a `State` must be stepped once.

The host calls are `jax.pure_callback`s with `vmap_method="broadcast_all"`: one host call
per batched step, with fixed result shapes. Inside a `shard_map` over the mesh axis
`shard_axis` (the trainer's data parallelism), each shard calls the host with its own
envs and owns a host vector of its own (by its index on the axis; a process holds the
vectors of its own devices), so each process steps the emulators of its share. Each call returns a token that the next one
takes, so XLA runs them in order; their results are consumed, so none is dropped. A separate env object owns a separate host vector
(the trainer's evaluation envs are their own object).
"""

from __future__ import annotations

import copy
import dataclasses
import functools
import os
from typing import Any, NamedTuple

import gymnasium as gym
import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from ceril_jax.registry import BRIDGED_ENVS, GYM_PREFIX
from ceril_jax.sim import render as R
from ceril_jax.sim.base import FrameEnv, step_info
from ceril_jax.sim.env_api import State


def make_host_env(env_id: str, **kwargs):
    """`gymnasium.make(env_id, **kwargs)` as the bridge makes its envs: Atari ids
    ("ALE/...") registered by ale-py first, and without a display SDL's dummy video
    driver for pygame's off-screen `rgb_array` rendering (rather than its probing for one,
    which prints XDG_RUNTIME_DIR errors on a headless machine). Done here, where an env
    is made, not on import."""
    if not (os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY")):
        os.environ.setdefault("SDL_VIDEODRIVER", "dummy")
    if env_id.startswith("ALE/") and env_id not in gym.registry:
        import ale_py

        gym.register_envs(ale_py)
    return gym.make(env_id, **kwargs)


class HostEnvError(RuntimeError):
    """A host env's own exception in its step, naming the env, the host env and the step.
    XLA carries only its text out of the callback, so the env that raised it also keeps
    it (`GymBridge.fault`): the trainer stops on it, saving, and on nothing else."""


PRESETS = {"pong": ("ALE/Pong-v5", {"frameskip": 1}, (84, 84))}
assert tuple(PRESETS) == BRIDGED_ENVS  # ceril_jax/registry.py names them for the config
# Labelled Pong RAM bytes (AtariARI, Anand et al. 2019): ball x / y, player and enemy
# paddle y, enemy and player score; `physics_index=PONG_LABELS` makes them mu.
PONG_LABELS = (49, 54, 51, 50, 13, 14)


@struct.dataclass
class HostState:
    """`State.pipeline_state` of a bridged env: the episode clock (the emulator's own
    state stays on the host)."""

    substep: jax.Array  # int32 host steps (frames) since the episode began
    terminated: jax.Array  # bool
    # int32 host calls so far, returned by each call and passed to the next: the data
    # dependency that orders the host calls inside a compiled program, and a check
    # that no state is stepped twice.
    token: jax.Array
    # int32 the host vector the env lives in: its shard's index on the mesh axis
    # `GymBridge.shard_axis` (0 without one).
    vector: jax.Array


@dataclasses.dataclass(frozen=True)
class HostSpec:
    """What the JAX side needs to know of a gymnasium env, read once on the host (`probe`)."""

    env_id: str
    kwargs: dict[str, Any]  # gymnasium.make options
    default_resolution: tuple[int, int]
    screen: tuple[int, int]  # rendered frame (rows, columns)
    state_size: int  # mu's size
    physics_index: tuple[int, ...]  # the entries of the host state that make mu (empty: all)
    discrete: bool
    num_actions: int  # discrete: the count (else 0)
    action_shape: tuple[int, ...]
    action_low: np.ndarray | None  # Box actions' bounds (None: discrete)
    action_high: np.ndarray | None
    max_episode_steps: int
    frame_dt: float  # seconds per rendered frame (1 / render_fps)
    atari: bool  # an ALE env (its grey screen and its state come from the emulator)


class HostReset(NamedTuple):
    """What a host reset returns, per env."""

    frame: np.ndarray  # uint8 [H, W, 3] the first frame
    physics: np.ndarray  # float32 [P] its mu
    token: np.ndarray  # int32 []


class HostStep(NamedTuple):
    """What a host step returns, per env (N: frames per decision, P: mu's size)."""

    frames: np.ndarray  # uint8 [N, H, W, 3]; after the decision's last frame, repeated
    rewards: np.ndarray  # float32 [N]
    valid: np.ndarray  # bool [N] frames the decision held for
    clock: np.ndarray  # int32 [N] each frame's index in its episode
    terminated: np.ndarray  # bool []
    truncated: np.ndarray  # bool []
    physics: np.ndarray  # float32 [N, P] mu at each frame
    next_frame: np.ndarray  # uint8 [H, W, 3] the next episode's first frame where this one ended, else the last
    next_physics: np.ndarray  # float32 [P] its mu
    token: np.ndarray  # int32 []


def _first(result):
    """An unbatched call's result: entry 0 of every field."""
    return type(result)(*(x[0] for x in result))


def host_seed(key: jax.Array) -> jax.Array:
    """The gymnasium `reset(seed=...)` an env's JAX reset key stands for."""
    return jax.random.randint(key, (), 0, 2**31 - 1)


def resolve(name: str) -> tuple[str, dict, tuple[int, int]]:
    """`gym:<id>` or a preset name -> (gymnasium id, make kwargs, default resolution)."""
    if name in PRESETS:
        return PRESETS[name]
    if not name.startswith(GYM_PREFIX) or len(name) == len(GYM_PREFIX):
        raise ValueError(f"unknown env name {name!r}: allowed values are 'gym:<gymnasium id>' or {sorted(PRESETS)}")
    return name[len(GYM_PREFIX) :], {}, (64, 64)


def probe(name: str, gym_kwargs: dict | None = None, physics_index: tuple[int, ...] = ()) -> HostSpec:
    """Make the env once on the host and read what the JAX side needs (checks the id and
    its rendering, in plain Python, before anything is compiled). Cached: validating a
    config and building its train and evaluation envs make the same env once."""
    items = tuple(sorted((gym_kwargs or {}).items()))
    index = tuple(int(i) for i in physics_index)
    try:
        hash(items)
    except TypeError:  # unhashable option values: not cached
        return _probe.__wrapped__(name, items, index)
    return _probe(name, items, index)


@functools.cache
def _probe(name: str, gym_items: tuple, physics_index: tuple[int, ...]) -> HostSpec:
    env_id, kwargs, resolution = resolve(name)
    kwargs = {**kwargs, **dict(gym_items)}
    try:
        env = make_host_env(env_id, render_mode="rgb_array", **kwargs)
    except gym.error.Error as e:
        raise ValueError(f"env={name!r}: gymnasium cannot make {env_id!r}: {e}") from None
    except TypeError as e:
        raise ValueError(f"env={name!r}: bad gymnasium option for {env_id!r}: {e}") from None
    try:
        if "rgb_array" not in env.metadata.get("render_modes", []):
            raise ValueError(
                f"env={name!r}: {env_id!r} has no 'rgb_array' render mode (render modes: {env.metadata.get('render_modes', [])})"
            )
        space = env.action_space
        if not isinstance(space, (gym.spaces.Discrete, gym.spaces.Box)):
            raise ValueError(f"env={name!r}: action space {space} is not supported (Discrete or Box)")
        env.reset(seed=0)
        frame = np.asarray(env.render())
        physics = _physics(env)
        index = tuple(int(i) for i in physics_index)
        if any(not 0 <= i < physics.shape[0] for i in index):
            raise ValueError(
                f"physics_index={physics_index!r} is invalid for env={name!r}: allowed values are indices in [0, {physics.shape[0]})"
            )
        fps = env.metadata.get("render_fps") or 50
        spec = env.spec
        return HostSpec(
            env_id=env_id,
            kwargs=kwargs,
            default_resolution=resolution,
            screen=frame.shape[:2],
            state_size=len(index) or int(physics.shape[0]),
            physics_index=index,
            discrete=isinstance(space, gym.spaces.Discrete),
            num_actions=int(space.n) if isinstance(space, gym.spaces.Discrete) else 0,
            action_shape=() if isinstance(space, gym.spaces.Discrete) else tuple(space.shape),
            action_low=None if isinstance(space, gym.spaces.Discrete) else np.asarray(space.low, np.float32),
            action_high=None if isinstance(space, gym.spaces.Discrete) else np.asarray(space.high, np.float32),
            max_episode_steps=(spec.max_episode_steps if spec is not None else None)
            or kwargs.get("max_num_frames_per_episode")
            or 108_000,
            frame_dt=1.0 / float(fps),
            atari=hasattr(env.unwrapped, "ale"),
        )
    finally:
        env.close()


def _physics(env) -> np.ndarray:
    """The projection target mu: Atari RAM scaled to [-1, 1], else `unwrapped.state`."""
    base = env.unwrapped
    if hasattr(base, "ale"):
        return base.ale.getRAM().astype(np.float32) / 128.0 - 1.0
    state = getattr(base, "state", None)
    if state is None:
        raise ValueError(f"{env.spec.id if env.spec else env}: no `unwrapped.state` to use as the physics state")
    return np.asarray(state, np.float32).ravel()


# Plain data among a classic-control env's attributes: its state, flags and constants
# (not its pygame surfaces or its spaces).
_PLAIN = (np.ndarray, np.generic, int, float, bool, str, type(None))


def snapshot(env) -> dict | None:
    """What restores a host env's episode exactly (`restore`), as plain data (numbers,
    arrays, bytes: `run_folder.encode_host_state` writes it), or None where it cannot be
    saved: ALE's emulator state with its RNG (`cloneState(include_rng=True)`, as its
    `serialize()` bytes), or a gymnasium classic-control env's plain attributes (`state`
    among them); with the env's generator and the time limit's step count."""
    base = env.unwrapped
    if hasattr(base, "ale"):
        # ALE keeps the action a sticky repeat applies (the last one) outside its state:
        # with sticky actions, a restored env's first frames may repeat another action.
        sticky = base.ale.getFloat("repeat_action_probability") > 0
        saved = {"ale": base.ale.cloneState(include_rng=True).serialize(), "sticky": sticky}
    elif type(base).__module__.startswith("gymnasium.envs.classic_control."):
        saved = {"attributes": {k: copy.deepcopy(v) for k, v in vars(base).items() if isinstance(v, _PLAIN)}}
    else:
        return None
    saved["np_random"] = base.np_random.bit_generator.state
    saved["elapsed_steps"] = getattr(_time_limit(env), "_elapsed_steps", None)
    return saved


def restore(env, saved: dict) -> None:
    """Put a `snapshot` back into an env made with the same id and options."""
    base = env.unwrapped
    if "ale" in saved:
        import ale_py

        base.ale.restoreState(ale_py.ALEState(saved["ale"]))
    else:
        for name, value in saved["attributes"].items():
            setattr(base, name, copy.deepcopy(value))
    base.np_random.bit_generator.state = saved["np_random"]
    limit = _time_limit(env)
    if limit is not None:
        limit._elapsed_steps = saved["elapsed_steps"]


def _time_limit(env):
    """gymnasium's `TimeLimit` in the env's wrapper chain, or None."""
    while env is not None and not isinstance(env, gym.wrappers.TimeLimit):
        env = getattr(env, "env", None)
    return env


def cropped_shape(spec: HostSpec, rows: slice, cols: slice) -> tuple[int, int]:
    """The host frames' shape after the viewport's crop."""
    return len(range(*rows.indices(spec.screen[0]))), len(range(*cols.indices(spec.screen[1])))


def ale_direct(env) -> bool:
    """Whether an env's frames can be stepped on its ALE interface directly: an Atari env
    with a fixed frame skip, discrete actions and no time limit of gymnasium's (ALE
    counts its own episode frames). Then one host step is what `AtariEnv.step` does,
    without the observation it copies and the wrappers' checks around it."""
    base = env.unwrapped
    return (
        hasattr(base, "ale")
        and isinstance(getattr(base, "_frameskip", None), int)
        and not getattr(base, "continuous", True)
        and _time_limit(env) is None
    )


class HostVector:
    """B gymnasium envs on the host, each stepped for its own number of frames. `grey`:
    Atari frames are ALE's own grey screen (`getScreenGrayscale`, what `obs_type=
    "grayscale"` returns) instead of the RGB render."""

    def __init__(self, name: str, spec: HostSpec, substeps: int, rows: slice, cols: slice, grey: bool = False):
        self.name, self.spec, self.substeps = name, spec, substeps
        self.rows, self.cols = rows, cols
        self.grey = grey
        self.envs: list = []
        self.direct = False  # ale_direct of the envs
        self.clock = np.zeros(0, np.int64)
        self.steps = 0  # host steps since the last reset call (for error messages)
        self.calls = 0  # host calls so far: the token of the latest state

    def _make(self, count: int):
        for env in self.envs[count:]:
            env.close()
        self.envs = self.envs[:count]
        while len(self.envs) < count:
            self.envs.append(make_host_env(self.spec.env_id, render_mode="rgb_array", **self.spec.kwargs))
        self.direct = all(ale_direct(env) for env in self.envs)
        if self.direct:  # the emulator's own screen buffer is read into this one
            height, width = self.spec.screen
            self._screen = np.empty((height, width) if self.grey else (height, width, 3), np.uint8)

    def _mu(self, env) -> np.ndarray:
        mu = _physics(env)
        return mu[list(self.spec.physics_index)] if self.spec.physics_index else mu

    def _frame(self, env) -> np.ndarray:
        if self.grey:
            return env.unwrapped.ale.getScreenGrayscale()[self.rows, self.cols]
        return np.asarray(env.render())[self.rows, self.cols]

    def _step_direct(self, env, action: int):
        """One `AtariEnv.step` (frame skip, reward, flags) on the ALE interface, and the
        frame (read straight into the screen buffer)."""
        base = env.unwrapped
        ale, action_id = base.ale, base._action_set[action]
        reward = sum(ale.act(action_id, 1.0) for _ in range(base._frameskip))
        terminated, truncated = ale.game_over(with_truncation=False), ale.game_truncated()
        (ale.getScreenGrayscale if self.grey else ale.getScreenRGB)(self._screen)
        return reward, terminated, truncated, self._screen[self.rows, self.cols]

    def _start(self, i: int, seed: int):
        env = self.envs[i]
        env.reset(seed=None if seed is None else int(seed))
        self.clock[i] = 0
        return self._frame(env), self._mu(env)

    def reset(self, seeds):
        seeds = np.asarray(seeds)
        batched = seeds.ndim == 1
        seeds = np.atleast_1d(seeds)
        self._make(len(seeds))
        self.clock = np.zeros(len(seeds), np.int64)
        self.steps = 0
        frames, physics = zip(*(self._start(i, s) for i, s in enumerate(seeds)))
        self.calls += 1
        out = HostReset(np.stack(frames), np.stack(physics), np.full(len(seeds), self.calls, np.int32))
        return out if batched else _first(out)

    def step(self, actions, counts, tokens):
        actions, counts, tokens = np.asarray(actions), np.asarray(counts), np.asarray(tokens)
        batched = counts.ndim == 1
        actions, counts = (actions, counts) if batched else (actions[None], counts[None])
        if len(counts) != len(self.envs):
            raise RuntimeError(
                f"env={self.name!r}: step with a batch of {len(counts)} envs after a reset of {len(self.envs)}"
            )
        if np.any(tokens != self.calls):
            raise RuntimeError(
                f"env={self.name!r}: a state from host call {int(np.min(tokens))} was stepped after call {self.calls}: "
                "a host-bridged state can be stepped only once (the emulator cannot go back)"
            )
        n, b = self.substeps, len(counts)
        frames = np.empty((b, n) + self._frame_shape, np.uint8)
        rewards = np.zeros((b, n), np.float32)
        valid = np.zeros((b, n), bool)
        clock = np.zeros((b, n), np.int32)
        physics = np.empty((b, n, self.spec.state_size), np.float32)
        terminated, truncated = np.zeros(b, bool), np.zeros(b, bool)
        next_frames = np.empty((b,) + self._frame_shape, np.uint8)
        next_physics = np.empty((b, self.spec.state_size), np.float32)
        for i, env in enumerate(self.envs):
            action = actions[i].item() if self.spec.discrete else actions[i]
            frame, mu, ended = None, None, False
            for j in range(n):
                if j < counts[i] and not ended:
                    try:
                        if self.direct:
                            reward, term, trunc, frame = self._step_direct(env, action)
                        else:
                            _, reward, term, trunc, _ = env.step(action)
                            frame = self._frame(env)
                    except Exception as e:  # the host env's own error, with where it happened
                        raise HostEnvError(
                            f"env={self.name!r} ({self.spec.env_id}): host env {i} raised during step "
                            f"{self.steps} (frame {self.clock[i]} of its episode): {type(e).__name__}: {e}"
                        ) from e
                    self.clock[i] += 1
                    mu = self._mu(env)
                    rewards[i, j], valid[i, j] = reward, True
                    terminated[i] |= bool(term)
                    truncated[i] |= bool(trunc)
                    ended = bool(term or trunc)
                elif frame is None:  # no frame stepped (count 0 is not allowed): keep shapes
                    frame, mu = self._frame(env), self._mu(env)
                frames[i, j], physics[i, j], clock[i, j] = frame, mu, self.clock[i]
            if ended:  # same-step auto-reset; the env's RNG, seeded at `reset`, goes on
                next_frames[i], next_physics[i] = self._start(i, None)
            else:
                next_frames[i], next_physics[i] = frame, mu
        self.steps += 1
        self.calls += 1
        token = np.full(b, self.calls, np.int32)
        out = HostStep(frames, rewards, valid, clock, terminated, truncated, physics, next_frames, next_physics, token)
        return out if batched else _first(out)

    @property
    def _frame_shape(self):
        return cropped_shape(self.spec, self.rows, self.cols) + (() if self.grey else (3,))

    def snapshot(self) -> dict | None:
        """The whole vector's state (`restore`), or None where an env cannot be saved."""
        envs = [snapshot(env) for env in self.envs]
        if any(e is None for e in envs):
            return None
        return {"envs": envs, "clock": self.clock.copy(), "steps": self.steps, "calls": self.calls}

    def restore(self, saved: dict) -> None:
        """Continue from a `snapshot` of a vector of as many envs (states from the call
        it was taken after step on)."""
        if len(saved["envs"]) != len(self.envs):
            raise ValueError(f"env={self.name!r}: a host state of {len(saved['envs'])} envs for {len(self.envs)}")
        for env, state in zip(self.envs, saved["envs"]):
            restore(env, state)
        self.clock, self.steps, self.calls = saved["clock"].copy(), saved["steps"], saved["calls"]

    def close(self):
        for env in self.envs:
            env.close()
        self.envs = []


class GymBridge(FrameEnv):
    """A gymnasium env behind `jax.pure_callback`, with the pure-JAX envs' contract.

    One sub-step is one host step (for Atari with `frameskip=1`, one emulator frame), so
    `max_steps` counts decisions of N frames and `substep_dt` is one frame's duration.
    Observations: grey frames [N, H, W] resized (antialiased linear) to `resolution`, RGB
    frames [N, H, W, 3] with `rgb=True`, or mu with `obs="state"`.
    """

    host_backed = True

    def __init__(
        self,
        name: str,
        substeps: int = 4,
        resolution: tuple[int, int] | None = None,
        obs: str = "pixels",
        rgb: bool = False,
        crop: tuple[float, float, float, float] = (0.0, 1.0, 0.0, 1.0),
        gym_kwargs: dict | None = None,
        physics_index: tuple[int, ...] = (),
        shard_axis: str | None = None,
    ):
        spec = probe(name, gym_kwargs, physics_index)
        self.name, self.spec = name, spec
        self.substeps, self.obs_kind = substeps, obs
        height, width = resolution if resolution is not None else spec.default_resolution
        sh, sw = spec.screen
        self.viewport = R.Viewport(int(height), int(width), (sw, sh), tuple(crop), rgb)
        # Atari's grey frames come from the emulator (ALE's own grey, one byte a pixel).
        self.host_grey = spec.atari and not rgb and obs != "state"
        self.hosts: dict[int, HostVector] = {}  # per shard (see HostState.vector)
        # The mesh axis a trainer shards the env batch over (each shard its own host vector).
        self.shard_axis = shard_axis
        self.fault: HostEnvError | None = None  # the first host env error of a step, kept
        self._resize_ops = self._resize_matrices()
        self.discrete, self.num_actions = spec.discrete, spec.num_actions
        self.max_steps = -(-spec.max_episode_steps // substeps)

    # ------------------------------------------------------------------ shapes
    @property
    def state_size(self) -> int:
        return self.spec.state_size

    @property
    def action_size(self) -> int:
        return self.num_actions if self.discrete else int(np.prod(self.spec.action_shape))

    @property
    def backend(self) -> str:
        return "host"

    def action_limit(self) -> float:
        """The largest bound of a continuous action space (1 for discrete spaces)."""
        high, low = self.spec.action_high, self.spec.action_low
        return 1.0 if high is None else float(max(np.max(np.abs(high)), np.max(np.abs(low))))

    @property
    def substep_dt(self) -> float:
        return self.spec.frame_dt

    @property
    def time_limit(self) -> float:
        return self.spec.max_episode_steps * self.substep_dt

    def _vector(self, index) -> HostVector:
        """The host vector of the shard `index` (the value of a host call's batch)."""
        indices = np.unique(np.asarray(index))
        if len(indices) != 1:
            raise RuntimeError(f"env={self.name!r}: one host call for the envs of shards {indices.tolist()}")
        i = int(indices[0])
        if i not in self.hosts:
            self.hosts[i] = HostVector(
                self.name, self.spec, self.substeps, *self.viewport.screen_slices(), grey=self.host_grey
            )
        return self.hosts[i]

    def host_state(self, token: int) -> dict | None:
        """The state of this process's host vectors (by shard) after the host call
        `token` (the token a runner's env states hold), or None where an env cannot be
        saved or a vector has moved past that call."""
        saved = {i: vector.snapshot() for i, vector in self.hosts.items()}
        if not saved or any(v is None or v["calls"] != token for v in saved.values()):
            return None
        return saved

    def restore_host_state(self, saved: dict) -> bool:
        """Put `host_state`'s vectors back (made by a reset of the same batch first);
        whether the continuation is exact (not with ALE's sticky actions, whose last
        action ALE does not save)."""
        if set(saved) != set(self.hosts):
            raise ValueError(f"env={self.name!r}: a host state of shards {sorted(saved)} for {sorted(self.hosts)}")
        for i, vector in saved.items():
            self.hosts[i].restore(vector)
        return not any(env.get("sticky") for vector in saved.values() for env in vector["envs"])

    def _shard(self) -> jax.Array:
        return jnp.int32(0) if self.shard_axis is None else jax.lax.axis_index(self.shard_axis).astype(jnp.int32)

    @property
    def _raw_shape(self):
        return cropped_shape(self.spec, *self.viewport.screen_slices()) + (() if self.host_grey else (3,))

    # ------------------------------------------------------------------ frames
    def _resize_matrices(self):
        """Row and column operators of `jax.image.resize(..., "linear", antialias=True)`,
        which is separable: resizing is two plain 2-D matmuls (fast on CPU, unlike
        XLA's gathers or a batched einsum); None where an axis keeps its size."""
        (h, w), vp = self._raw_shape[:2], self.viewport

        def operator(n_in, n_out):
            if n_in == n_out:
                return None
            return np.asarray(jax.image.resize(np.eye(n_in, dtype=np.float32), (n_out, n_in), "linear", antialias=True))

        return operator(h, vp.height), operator(w, vp.width)

    def _resize(self, image):
        """[..., h, w] -> [..., H, W]."""
        rows, cols = self._resize_ops
        lead, (h, w) = image.shape[:-2], image.shape[-2:]
        if cols is not None:
            image = (image.reshape(-1, w) @ jnp.asarray(cols.T)).reshape(lead + (h, cols.shape[0]))
            w = cols.shape[0]
        if rows is not None:
            flipped = image.swapaxes(-1, -2).reshape(-1, h) @ jnp.asarray(rows.T)
            image = flipped.reshape(lead + (w, rows.shape[0])).swapaxes(-1, -2)
        return image

    def process(self, rgb: jax.Array) -> jax.Array:
        """Host RGB uint8 [..., h, w, 3] -> [..., H, W] grey (BT.601 luma) or RGB in [0, 1]
        (host grey frames [..., h, w]: resized only)."""
        image = rgb.astype(jnp.float32) / 255.0
        if self.host_grey:
            image = self._resize(image)
        elif self.viewport.rgb:
            image = jnp.moveaxis(self._resize(jnp.moveaxis(image, -1, 0)), 0, -1)
        else:  # elementwise: XLA's CPU dot with a contraction of 3 is slow
            luma = R.LUMA
            image = self._resize(image[..., 0] * luma[0] + image[..., 1] * luma[1] + image[..., 2] * luma[2])
        return jnp.clip(image, 0.0, 1.0)

    # ------------------------------------------------------------------ host calls
    def _host_reset(self, seed, vector):
        shapes = HostReset(
            frame=jax.ShapeDtypeStruct(self._raw_shape, jnp.uint8),
            physics=jax.ShapeDtypeStruct((self.state_size,), jnp.float32),
            token=jax.ShapeDtypeStruct((), jnp.int32),
        )
        reset = lambda seed, vector: self._vector(vector).reset(seed)  # noqa: E731
        return jax.pure_callback(reset, shapes, seed, vector, vmap_method="broadcast_all")

    def _host_step(self, action, counts, token, vector):
        n, p = self.substeps, self.state_size
        shapes = HostStep(
            frames=jax.ShapeDtypeStruct((n,) + self._raw_shape, jnp.uint8),
            rewards=jax.ShapeDtypeStruct((n,), jnp.float32),
            valid=jax.ShapeDtypeStruct((n,), jnp.bool_),
            clock=jax.ShapeDtypeStruct((n,), jnp.int32),
            terminated=jax.ShapeDtypeStruct((), jnp.bool_),
            truncated=jax.ShapeDtypeStruct((), jnp.bool_),
            physics=jax.ShapeDtypeStruct((n, p), jnp.float32),
            next_frame=jax.ShapeDtypeStruct(self._raw_shape, jnp.uint8),
            next_physics=jax.ShapeDtypeStruct((p,), jnp.float32),
            token=jax.ShapeDtypeStruct((), jnp.int32),
        )

        def step(action, counts, token, vector):
            try:
                return self._vector(vector).step(action, counts, token)
            except HostEnvError as e:
                self.fault = self.fault or e
                raise

        return jax.pure_callback(step, shapes, action, counts, token, vector, vmap_method="broadcast_all")

    # ------------------------------------------------------------------ brax contract
    def reset(self, rng: jax.Array, params=None) -> State:
        vector = self._shard()
        first = self._host_reset(host_seed(rng), vector)
        return self._start(first.frame, first.physics, first.token, vector)

    def restart(self, state: State, rng: jax.Array) -> State:
        """The first state of the episode that follows `state` (already reset on the host)."""
        ps = state.pipeline_state
        return self._start(state.info["next_rgb"], state.info["next_physics"], ps.token, ps.vector)

    def _start(self, rgb, physics, token, vector) -> State:
        n = self.substeps
        ps = HostState(substep=jnp.int32(0), terminated=jnp.bool_(False), token=token, vector=vector)
        info = self._info(
            ps,
            jnp.zeros(n),
            jnp.ones(n, bool),
            jnp.zeros(n, jnp.int32),
            jnp.bool_(False),
            jnp.broadcast_to(physics, (n,) + physics.shape),
            physics,
            rgb,
            physics,
        )
        return State(
            pipeline_state=ps,
            # The first frame, processed once, stands for each of the N.
            obs=physics if self.obs_kind == "state" else jnp.broadcast_to(self.process(rgb), (n,) + self._obs_frame),
            reward=jnp.float32(0.0),
            done=jnp.float32(0.0),
            metrics={},
            info=info,
        )

    def step(self, state: State, action: jax.Array, params=None, num_substeps=None) -> State:
        n = self.substeps
        counts = jnp.asarray(n if num_substeps is None else num_substeps, jnp.int32)
        action = jnp.asarray(action, jnp.int32 if self.discrete else jnp.float32)
        if not self.discrete:
            action = jnp.clip(action.reshape(self.spec.action_shape), self.spec.action_low, self.spec.action_high)
        r = self._host_step(action, counts, state.pipeline_state.token, state.pipeline_state.vector)
        ps = HostState(
            substep=state.pipeline_state.substep + jnp.sum(r.valid).astype(jnp.int32),
            terminated=r.terminated,
            token=r.token,
            vector=state.pipeline_state.vector,
        )
        info = self._info(
            ps, r.rewards, r.valid, r.clock, r.truncated, r.physics, r.physics[-1], r.next_frame, r.next_physics
        )
        return state.replace(
            pipeline_state=ps,
            obs=self._observe(r.frames, r.physics[-1]),
            reward=jnp.sum(r.rewards),
            done=(r.terminated | r.truncated).astype(jnp.float32),
            info={**state.info, **info},
        )

    @property
    def _obs_frame(self) -> tuple[int, ...]:
        """One observed frame's shape."""
        vp = self.viewport
        return (vp.height, vp.width) + ((3,) if vp.rgb else ())

    def _observe(self, rgb, physics):
        return physics if self.obs_kind == "state" else self.process(rgb)

    def _info(self, ps, rewards, valid, clock, truncated, frame_physics, physics, next_rgb, next_physics) -> dict:
        return {
            **step_info(ps, truncated, physics, clock, valid, rewards, frame_physics, self.substep_dt),
            # The next episode's first frame and mu where this step ended one (else this
            # step's last): `restart` starts from them.
            "next_rgb": next_rgb,
            "next_physics": next_physics,
        }
