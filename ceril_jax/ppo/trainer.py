"""Continuous-time PPO, end to end on device: `make_train(config)`.

One jitted program per chunk of updates: rollout (physics, rendering, event synthesis,
streaming encoder), continuous-time GAE and the PPO epochs all run inside `lax.scan`s;
Python only starts it, logs and checkpoints between chunks.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from functools import partial
from pathlib import Path
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import optax
from flax import struct
from jax.sharding import Mesh

from ceril_jax import config as C
from ceril_jax import events as ev
from ceril_jax import nets, sim
from ceril_jax.config import TrainConfig
from ceril_jax.ppo import losses
from ceril_jax.ppo import normalize as running
from ceril_jax.ppo.devices import DATA, data_mesh, per_shard, replicated, runner_shardings
from ceril_jax.ppo.gae import continuous_gae, decision_substeps, interval_reward, next_values
from ceril_jax.ppo.inputs import INPUT_KINDS
from ceril_jax.ppo.losses import ProjectionBatch, decision_sequences, join_params, split_params
from ceril_jax.sim.env_api import State

__all__ = [
    "PolicyParams",
    "ProjectionBatch",
    "Runner",
    "Setup",
    "Trainer",
    "TrainEnv",
    "from_older_layout",
    "join_params",
    "make_policy",
    "make_setup",
    "run_episodes",
    "make_train",
    "runner_template",
    "split_params",
]


# ----------------------------------------------------------------------------- envs
def event_camera(cfg: TrainConfig) -> ev.EventConfig:
    """The event camera of `events.*` (its constructor checks the fields, naming them)."""
    return ev.EventConfig(**dataclasses.asdict(cfg.events))


def env_options(cfg: TrainConfig) -> dict:
    """`sim.make`'s options for the config's env, checked as the env and the event camera
    check them (named errors, nothing built): the checks that need the env itself, which
    `config.parse` leaves to where the env is built (`check_run_options` runs them before
    anything is written)."""
    s = cfg.sim
    event_camera(cfg)  # it names its own bad fields
    options = dict(substeps=s.substeps, resolution=(s.height, s.width), crop=s.crop)
    d = s.disturbance
    if d.rate or d.magnitude or d.target:
        options["disturbance"] = sim.Disturbance(d.rate, d.magnitude, d.target)
    if s.physics_index:
        options["physics_index"] = s.physics_index
    sim.validate_options(cfg.env, options, prefix="sim.")  # errors named as the config's keys
    return options


class TrainEnv:
    """The env stack a model reads from, with auto-reset and the model's input view.

    `step` returns the post-step state with, for episodes that ended, the *reset* state
    in its place (brax's convention) and the final observation and physics kept aside
    for the truncation bootstrap and the logs. `transform`, a function of one env's
    model input, changes what the model sees in training and evaluation (gymnasium's
    `TransformObservation`; experiments/noisy_state.py adds noise to the true state).
    """

    def __init__(
        self,
        cfg: TrainConfig,
        model_input: str,
        transform: Callable[[jax.Array], jax.Array] | None = None,
        shard_axis: str | None = None,
    ):
        s = cfg.sim
        options = env_options(cfg)
        if shard_axis is not None:  # a bridged env on a mesh: each shard steps its own host envs
            options["shard_axis"] = shard_axis
        self.kind = INPUT_KINDS[model_input]
        camera = event_camera(cfg)
        self.base, self.env = self.kind.make_env(cfg.env, options, camera)
        self.transform = transform
        # Transformed inputs (noise, ...) are no longer bounded counts: stored as computed.
        self.obs_storage = None if transform is not None else self.kind.storage_dtype(camera, s.substeps)
        c = cfg.control
        # Event-triggered control: each decision held until `min_events` events arrived
        # (EventEnv.step_triggered, one step's work); else `num_substeps` from outside.
        self.trigger = (c.min_events, c.min_substeps, c.max_substeps or s.substeps) if c.mode == "events" else None

    # What the trainer reads of the env (the layers under the stack stay its own).
    input = property(lambda self: self.kind.name)
    host_backed = property(lambda self: self.base.host_backed)
    max_steps = property(lambda self: self.base.max_steps)
    state_size = property(lambda self: self.base.state_size)
    action_size = property(lambda self: self.base.action_size)
    discrete = property(lambda self: self.base.discrete)

    def step_one(self, state, action, num_substeps):
        """One env's decision: `num_substeps` sub-steps, or as the event trigger decides."""
        if self.trigger is not None:
            return self.env.step_triggered(state, action, *self.trigger)[0]
        return self.env.step(state, action, num_substeps=num_substeps)

    def view(self, obs):
        """The model's input from the env's observation (one env)."""
        obs = self.kind.view(obs)
        return obs if self.transform is None else self.transform(obs)

    def film_frames(self, state):
        """The N frames one env's decision shows in a film."""
        return self.kind.film_frames(self.base, state)

    def reset(self, key):
        return self.env.reset(key)

    def step(self, states, actions, keys, num_substeps):
        """One decision of a batch of envs: (merged, after) as the class says. The
        ended episodes' restarts are computed only when some episode ended (their
        frames, events and, for a host env, resized first frames cost as much as a step)."""
        after = jax.vmap(self.step_one)(states, actions, num_substeps)

        def restarted(after):
            def one(after, key):
                fresh = self.env.restart(after, key)
                return jax.tree.map(lambda r, a: jnp.where(after.done > 0, r, a), fresh, after)

            return jax.vmap(one)(after, keys)

        merged = jax.lax.cond(jnp.any(after.done > 0), restarted, lambda after: after, after)
        return merged.replace(reward=after.reward, done=after.done), after


# ----------------------------------------------------------------------------- state
@struct.dataclass
class Stats:
    episode_return: jax.Array  # [E] running return of the current episode
    episode_length: jax.Array  # [E] env steps
    discounted_return: jax.Array  # [E] discounted return so far (ppo.normalize_reward's statistic)


Params = dict[str, Any]  # the model's flax variables: {"params": ...}
Normalizer = dict[str, dict]  # the running statistics the run keeps (ppo/normalize.py)


class PolicyParams(NamedTuple):
    """What acting reads (brax's `(normalizer_params, policy_params)`): the model's
    variables and the running statistics its inputs are normalised by."""

    params: Params
    normalizer: Normalizer


@struct.dataclass
class Runner:
    params: Params
    normalizer: Normalizer  # updated by the rollout, read by acting; not trained
    opt_state: tuple[optax.OptState, optax.OptState]  # the heads' and the body's
    env_state: State  # batched
    carry: Any  # encoder carry pytree, batched (() for feed-forward models)
    reset: jax.Array  # [E] the next decision starts an episode
    stats: Stats
    key: jax.Array
    update: jax.Array  # int32 updates done
    substeps: jax.Array  # int32 sub-steps done, exactly (env steps: substeps / N)

    @property
    def policy_params(self) -> PolicyParams:
        return PolicyParams(self.params, self.normalizer)

    @property
    def learnt(self) -> dict:
        """What training changes and a checkpoint must hold finite: the parameters, the
        running statistics and the optimiser states."""
        return {"params": self.params, "normalizer": self.normalizer, "opt_state": self.opt_state}


@struct.dataclass
class _RunnerWithStatisticsInParams:
    """The runner as checkpoints before `Runner.normalizer` saved it: the running
    statistics inside `params` (`normalize.VARIABLE_NAMES`)."""

    params: Params
    opt_state: tuple[optax.OptState, optax.OptState]
    env_state: State
    carry: Any
    reset: jax.Array
    stats: Stats
    key: jax.Array
    update: jax.Array
    substeps: jax.Array


def from_older_layout(template: Runner):
    """(the older checkpoint layout of `template`, the function that turns a runner
    restored in it into a `Runner`): `Checkpoints`' fallback, so that run folders
    written before the normalizer had its own field still resume and evaluate."""
    names = {new: old for old, new in running.VARIABLE_NAMES.items()}
    same = {
        f.name: getattr(template, f.name)
        for f in dataclasses.fields(template)
        if f.name not in ("params", "normalizer")
    }
    params = {**template.params, **{names[k]: v for k, v in template.normalizer.items()}}
    older = _RunnerWithStatisticsInParams(params=params, **same)

    def convert(restored: _RunnerWithStatisticsInParams) -> Runner:
        same = {f.name: getattr(restored, f.name) for f in dataclasses.fields(restored) if f.name != "params"}
        params = {k: v for k, v in restored.params.items() if k not in running.VARIABLE_NAMES}
        normalizer = {running.VARIABLE_NAMES[k]: v for k, v in restored.params.items() if k in running.VARIABLE_NAMES}
        return Runner(params=params, normalizer=normalizer, **same)

    return older, convert


class Transition(NamedTuple):
    obs: jax.Array
    valid: jax.Array  # [N] the observation's bins inside its decision interval
    carry: Any
    reset: jax.Array
    action: jax.Array
    log_prob: jax.Array
    value: jax.Array
    final_value: jax.Array  # V of the episode's final observation where it was truncated here (else unused)
    reward: jax.Array
    delta: jax.Array
    substeps: jax.Array  # int32 sub-steps the decision held for (N delta, exactly)
    terminated: jax.Array
    done: jax.Array
    physics: jax.Array  # mu at the observation's time (projection target)
    episode_return: jax.Array  # return of the episode that ended here (0 otherwise)
    episode_length: jax.Array
    events: jax.Array  # events in the interval
    dropped: jax.Array  # events an event list could not hold (0 without a list: volumes are exact)
    head_input: jax.Array  # what the heads read in the rollout (cached for the heads' epochs)
    critic_state: jax.Array  # [state_size] what an asymmetric critic read (`net.critic_input=state`), else [0]
    teacher: Any  # the teacher's action distribution at mu (`teacher=`), else None


class EvalCarry(NamedTuple):
    state: State  # batched
    carry: Any  # encoder carry
    reset: jax.Array
    episode_return: jax.Array
    alive: jax.Array  # 1 until the episode ends
    decisions: jax.Array
    key: jax.Array


class Trainer(NamedTuple):
    """A run's pieces, bound to its `Setup` by `make_train` (its config, model and envs
    read through it)."""

    init: Callable[[jax.Array], Runner]  # key -> Runner
    rollout: Callable[[Runner], tuple[Runner, Transition]]  # one rollout [T, E], no update
    # (Runner after the rollout, its Transition [T, E]) -> (advantages, returns) [T, E]
    targets: Callable[[Runner, Transition], tuple[jax.Array, jax.Array]]
    # (runner, until) -> up to updates_per_chunk updates, stopping once `until` sub-steps
    # (default: the budget) are done, and their metrics
    train_chunk: Callable[..., tuple[Runner, dict[str, jax.Array]]]
    # (params, normalizer, Transition [T, E]) -> the encoder's projection loss on a rollout (detached encoder)
    projection_loss: Callable[[Params, Normalizer, Transition], jax.Array]
    # (policy params, key) -> per-episode returns [eval_episodes]
    evaluate: Callable[[PolicyParams, jax.Array], jax.Array]
    setup: Setup  # what the pieces are bound to

    @property
    def config(self) -> TrainConfig:
        return self.setup.config

    @property
    def model(self) -> nets.ModelSpec:
        return self.setup.model

    @property
    def env(self) -> TrainEnv:
        return self.setup.env

    @property
    def eval_env(self) -> TrainEnv:
        return self.setup.eval_env

    @property
    def max_decisions(self) -> int:
        return self.setup.max_decisions


def _model_spec(cfg: TrainConfig, env: TrainEnv) -> nets.ModelSpec:
    obs = jax.eval_shape(lambda k: env.view(env.reset(k).obs), jax.random.PRNGKey(0))
    m = cfg.net
    options = {name: getattr(m, name) for name in nets.MODELS[cfg.model].options}
    if "decay_init" in options:
        options["decay_init"] = tuple(options["decay_init"])
    return nets.make_model(
        cfg.model,
        obs_shape=obs.shape,
        action_size=env.action_size,
        discrete=env.discrete,
        state_size=env.state_size,
        detach_encoder=m.detach_encoder,
        hidden=m.hidden,
        head_input=m.head_input,
        head_stack=m.head_stack,
        critic_input=m.critic_input,
        **options,
    )


# ----------------------------------------------------------------------------- setup
@dataclasses.dataclass(frozen=True)
class Setup:
    """What every piece of a run reads, built once by `make_setup`: the config, the env
    stacks, the model and its optimisers, and the device mesh. The pieces below are pure
    functions of it (bound with `functools.partial` by `make_train`, as brax's PPO does)."""

    config: TrainConfig
    env: TrainEnv
    eval_env: TrainEnv  # the same object for pure-JAX envs; own host envs when bridged
    model: nets.ModelSpec
    optimisers: losses.Optimisers
    mesh: Mesh
    obs_storage: Any  # the dtype the rollout stores the model's inputs in (None: as computed)
    vstep: Callable  # the batched env step (per device shard for bridged envs on a mesh)
    vreset: Callable
    max_decisions: int  # decisions that cover the longest episode
    teacher: Callable | None = None  # mu [B, state] -> the teacher's action distribution (`teacher=`)

    @property
    def agent(self):
        return self.model.module

    @property
    def num_envs(self) -> int:
        return self.config.ppo.num_envs

    @property
    def substeps(self) -> int:
        return self.config.sim.substeps

    @property
    def batch(self) -> int:
        return self.config.ppo.num_envs * self.config.ppo.num_steps

    @property
    def budget(self) -> int:
        """The run's sub-steps."""
        return self.config.total_steps * self.config.sim.substeps


def make_setup(cfg: TrainConfig, observation_transform: Callable[[jax.Array], jax.Array] | None = None) -> Setup:
    """The envs, model, optimisers and mesh of a run (nothing traced or compiled)."""
    # Data parallel (ppo/devices.py): the env batch split over the mesh, the rest
    # replicated, in and out of every jitted program that carries the runner.
    mesh = data_mesh(cfg.devices)
    # A bridged env on several devices: each device's shard of the env batch calls the
    # host with its own envs, kept in a host vector of its own (each process steps the
    # emulators of its share).
    sharded_host = sim.is_bridged(cfg.env) and mesh.size > 1
    model_input = nets.MODELS[cfg.model].input
    env = TrainEnv(cfg, model_input, observation_transform, DATA if sharded_host else None)
    # The pure-JAX envs are pure functions: evaluation uses the same stack with its own
    # seeds. A host-bridged env owns host state, so evaluation gets its own (unsharded)
    # envs there, on which the model's shapes are also traced (outside the mesh, where
    # the shard axis is unbound).
    eval_env = TrainEnv(cfg, model_input, observation_transform) if env.host_backed else env
    model = _model_spec(cfg, eval_env)
    vstep, vreset = env.step, jax.vmap(env.reset)
    if sharded_host:
        vstep, vreset = per_shard(vstep, mesh), per_shard(vreset, mesh)
    return Setup(
        config=cfg,
        env=env,
        eval_env=eval_env,
        model=model,
        optimisers=losses.optimisers(cfg.ppo),
        mesh=mesh,
        obs_storage=env.obs_storage,
        vstep=vstep,
        vreset=vreset,
        max_decisions=episode_decisions(cfg, env.max_steps),
        teacher=load_teacher(cfg),
    )


def check_teacher(cfg: TrainConfig) -> None:
    """`teacher=` names a `model=state` run folder on the run's env (its saved config
    read, nothing restored): a named error otherwise, before anything is written."""
    if not cfg.teacher:
        return
    path = Path(cfg.teacher) / "config.yaml"
    try:
        saved = C.load_saved(path)
    except (OSError, ValueError) as e:
        raise ValueError(f"teacher={cfg.teacher!r} is invalid: no run folder's config at {path} ({e})") from None
    if saved.model != "state" or saved.env != cfg.env:
        raise ValueError(
            f"teacher={cfg.teacher!r} is invalid: it is a model={saved.model} run on env={saved.env}; "
            f"a teacher is a model=state run on env={cfg.env}"
        )


def check_run_options(cfg: TrainConfig) -> None:
    """The checks that need more than the config: the env's and the event camera's
    (`env_options`) and a teacher's run folder (`check_teacher`). Named errors, nothing
    built; `train` calls this for every way a run starts, before anything is written."""
    env_options(cfg)
    check_teacher(cfg)


def load_teacher(cfg: TrainConfig) -> Callable | None:
    """The teacher's policy (`teacher=`: the parameters of its best checkpoint, constants
    of the traced program) as a function of a batch of true states mu [B, state] -> its
    action distribution; None without a teacher."""
    if not cfg.teacher:
        return None
    from ceril_jax.evaluate import load_run

    check_teacher(cfg)
    teacher_setup, teacher_runner = load_run(Path(cfg.teacher))
    policy = make_policy(teacher_setup, teacher_runner.policy_params, deterministic=True)

    def teacher(mu):
        n = mu.shape[0]
        _, out = policy(mu, None, teacher_setup.model.initial_carry(n), jnp.ones(n, bool), None)
        # One distribution per decision (a Gaussian's log std is shared), so that the
        # rollout stores it with each transition.
        return jax.tree.map(lambda x: jnp.broadcast_to(x, (n,) + x.shape[-1:]), out.policy)

    return teacher


# ----------------------------------------------------------------------------- acting
def observe(setup: Setup, normalizer: Normalizer, obs, env: TrainEnv | None = None):
    """The model's input for a batch of observations of `env` (default: the training
    env), normalised by the running statistics where the run keeps them."""
    obs = jax.vmap((env or setup.env).view)(obs)
    stats = normalizer.get(running.OBSERVATIONS)
    return obs if stats is None else running.normalize(stats, obs)


def act(setup: Setup, params: Params, obs, carry, reset, key, greedy=False, valid=None, critic_state=None):
    """The agent's output on a batch of model inputs, and its sampled (or modal) action."""
    out = setup.agent.apply(params, obs, carry, reset, valid, critic_state=critic_state)
    action = out.policy.mode() if greedy else out.policy.sample(key)
    return out, action


def decision_interval(setup: Setup, state: State, key) -> jax.Array:
    """Sub-steps each env's decision holds for (the continuous-time control; the event
    trigger decides inside the env's step: `TrainEnv.step_one`)."""
    c = setup.config.control
    n_max = c.max_substeps or setup.substeps
    if c.mode == "random":
        return jax.random.randint(key, (state.reward.shape[0],), c.min_substeps, n_max + 1)
    return jnp.full(state.reward.shape, n_max, jnp.int32)


def make_policy(setup: Setup, policy_params: PolicyParams, deterministic: bool = True):
    """`policy(obs, valid, carry, reset, key) -> (action, AgentOutput)`: the agent's
    actions, greedy or sampled, for a batch of the evaluation envs' observations `obs`
    (`valid`: the bins inside their decision intervals) with the encoder's `carry`
    (`reset`: where an episode starts). Acting needs no env and no trainer (brax's
    `make_policy`); `run_episodes` steps envs with it."""
    params, normalizer = policy_params

    def policy(obs, valid, carry, reset, key):
        obs = observe(setup, normalizer, obs, setup.eval_env)
        out, action = act(setup, params, obs, carry, reset, key, greedy=deterministic, valid=valid)
        return action, out

    return policy


def run_episodes(setup: Setup, policy, key, episodes: int, decisions: int, record=None):
    """The env loop of evaluation: `episodes` fresh evaluation envs (their seeds from
    `key`), each decision `policy`'s (`make_policy`) action held for the configured
    interval, no auto-reset. Without `record`, until every episode ended or `decisions`
    were made; with `record(before, after, out, action, alive) -> dict` of arrays, for
    `decisions` decisions, its rows stacked [decisions, ...] (an ended episode's env goes
    on being stepped; `alive` says which). Returns (returns [episodes], rows or None)."""
    n = episodes
    k_reset, k_run = jax.random.split(key)

    def step(c: EvalCarry):
        k_step, key = jax.random.split(c.key)
        k_act, k_interval = jax.random.split(k_step)
        action, out = policy(c.state.obs, c.state.info["frame_valid"], c.carry, c.reset, k_act)
        state = jax.vmap(setup.eval_env.step_one)(c.state, action, decision_interval(setup, c.state, k_interval))
        after = EvalCarry(
            state=state,
            carry=out.carry,
            reset=jnp.zeros(n, bool),
            episode_return=c.episode_return + c.alive * state.reward,
            alive=c.alive * (1.0 - state.done),
            decisions=c.decisions + 1,
            key=key,
        )
        return after, out, action

    start = EvalCarry(
        state=jax.vmap(setup.eval_env.reset)(jax.random.split(k_reset, n)),
        carry=setup.model.initial_carry(n),
        reset=jnp.ones(n, bool),
        episode_return=jnp.zeros(n),
        alive=jnp.ones(n),
        decisions=jnp.int32(0),
        key=k_run,
    )
    if record is None:
        going = lambda c: jnp.any(c.alive > 0) & (c.decisions < decisions)  # noqa: E731
        return jax.lax.while_loop(going, lambda c: step(c)[0], start).episode_return, None

    def recorded(c, _):
        after, out, action = step(c)
        return after, record(c.state, after.state, out, action, c.alive)

    end, rows = jax.lax.scan(recorded, start, None, length=decisions)
    return end.episode_return, rows


# ----------------------------------------------------------------------------- training
def init_runner(setup: Setup, key) -> Runner:
    """A new run's state: parameters, optimiser states, envs reset, counters at 0."""
    p, n = setup.config.ppo, setup.num_envs
    k_params, k_env, key = jax.random.split(key, 3)
    params = setup.model.init(k_params, 1)
    state_size = setup.env.state_size
    sizes = {
        running.OBSERVATIONS: state_size if p.normalize_obs else 0,
        running.TARGETS: state_size if p.normalize_targets else 0,
        running.RETURNS: 1 if p.normalize_reward else 0,
    }
    heads, body = split_params(params)
    return Runner(
        params=params,
        normalizer={name: running.init_stats(size) for name, size in sizes.items() if size},
        opt_state=(setup.optimisers.heads.init(heads), setup.optimisers.body.init(body)),
        env_state=setup.vreset(jax.random.split(k_env, n)),
        carry=setup.model.initial_carry(n),
        reset=jnp.ones(n, bool),
        stats=Stats(jnp.zeros(n), jnp.zeros(n), jnp.zeros(n)),
        key=key,
        update=jnp.int32(0),
        substeps=jnp.int32(0),
    )


def _observed_statistics(setup: Setup, normalizer: Normalizer, state: State) -> Normalizer:
    """The running statistics after this batch's observations and projection targets
    (they take each batch before normalising it, as SB3's VecNormalize)."""
    normalizer = dict(normalizer)
    if running.OBSERVATIONS in normalizer:
        normalizer[running.OBSERVATIONS] = running.update_stats(
            normalizer[running.OBSERVATIONS], jax.vmap(setup.env.view)(state.obs)
        )
    if running.TARGETS in normalizer:
        normalizer[running.TARGETS] = running.update_stats(normalizer[running.TARGETS], state.info["physics"])
    return normalizer


def critic_state(setup: Setup, normalizer: Normalizer, physics) -> jax.Array | None:
    """What an asymmetric critic (`net.critic_input=state`) reads of the true state mu:
    mu in the projection targets' running units where the run keeps them; None where the
    critic reads what the actor reads."""
    if setup.agent.critic_input == "heads":
        return None
    stats = normalizer.get(running.TARGETS)
    return physics if stats is None else running.normalize(stats, physics)


def value_of(setup: Setup, policy_params: PolicyParams, state: State, carry, reset) -> jax.Array:
    """V of a batch of env states as the rollout's values are computed: from the
    observation with `carry`, or (an asymmetric critic) from the true state alone."""
    params, normalizer = policy_params
    mu = critic_state(setup, normalizer, state.info["physics"])
    if mu is not None:
        return setup.agent.apply(params, mu, method=setup.agent.state_value)
    obs = observe(setup, normalizer, state.obs)
    return setup.agent.apply(params, obs, carry, reset, state.info["frame_valid"]).value


def _final_value(setup: Setup, policy_params: PolicyParams, after: State, carry, truncated):
    """V of each truncated episode's final observation, with the carry its decision
    produced; evaluated only when some env was truncated, and on its own (the carry is
    not advanced by it: no observation is processed twice)."""
    n = setup.num_envs
    return jax.lax.cond(
        jnp.any(truncated > 0),
        lambda: value_of(setup, policy_params, after, carry, jnp.zeros(n, bool)),
        lambda: jnp.zeros(n),
    )


def rollout_step(setup: Setup, runner: Runner, _=None) -> tuple[Runner, Transition]:
    """One decision of every env: act, step (auto-reset), and the transition it makes."""
    p, n, substeps = setup.config.ppo, setup.num_envs, setup.substeps
    key, k_act, k_reset, k_interval = jax.random.split(runner.key, 4)
    state, params = runner.env_state, runner.params
    normalizer = _observed_statistics(setup, runner.normalizer, state)
    obs, valid = observe(setup, normalizer, state.obs), state.info["frame_valid"]
    mu = critic_state(setup, normalizer, state.info["physics"])
    out, action = act(setup, params, obs, runner.carry, runner.reset, k_act, valid=valid, critic_state=mu)
    merged, after = setup.vstep(
        state, action, jax.random.split(k_reset, n), decision_interval(setup, state, k_interval)
    )
    info = after.info
    reward, delta = interval_reward(info["substep_reward"], info["frame_valid"], substeps, p.gamma)
    terminated = info["terminated"].astype(jnp.float32)
    done = after.done
    final_value = _final_value(setup, PolicyParams(params, normalizer), after, out.carry, done * (1.0 - terminated))
    ep_return = runner.stats.episode_return + after.reward
    discounted = runner.stats.discounted_return * p.gamma**delta + reward
    if p.normalize_reward:
        # SB3's VecNormalize reward scaling: divided by the running std of the
        # discounted return (continuous time: gamma^Delta per decision), not centred.
        returns_stats = running.update_stats(normalizer[running.RETURNS], discounted[:, None])
        normalizer = {**normalizer, running.RETURNS: returns_stats}
        reward = running.scale(returns_stats, reward)
    ep_length = runner.stats.episode_length + delta
    transition = Transition(
        obs=obs if setup.obs_storage is None else obs.astype(setup.obs_storage),
        valid=valid,
        carry=runner.carry,
        reset=runner.reset,
        action=action,
        log_prob=out.policy.log_prob(action),
        value=out.value,
        final_value=final_value,
        reward=reward,
        delta=delta,
        substeps=decision_substeps(info["frame_valid"]),
        terminated=terminated,
        done=done,
        physics=state.info["physics"],
        episode_return=ep_return * done,
        episode_length=ep_length * done,
        events=info.get("n_events", jnp.zeros(n)).astype(jnp.float32),
        head_input=out.head_input,
        critic_state=jnp.zeros((n, 0)) if mu is None else mu,
        teacher=None if setup.teacher is None else setup.teacher(state.info["physics"]),
        dropped=info.get("n_dropped", jnp.zeros(n, jnp.int32)).astype(jnp.float32),
    )
    stats = Stats(ep_return * (1 - done), ep_length * (1 - done), discounted * (1 - done))
    runner = runner.replace(
        normalizer=normalizer, env_state=merged, carry=out.carry, reset=done > 0, stats=stats, key=key
    )
    return runner, transition


def rollout(setup: Setup, runner: Runner) -> tuple[Runner, Transition]:
    """`ppo.num_steps` decisions of every env: the runner after them and their
    transitions [T, E] (no update)."""
    return jax.lax.scan(partial(rollout_step, setup), runner, None, length=setup.config.ppo.num_steps)


def targets(setup: Setup, runner: Runner, traj: Transition):
    """Advantages and returns of the rollout `traj` that left `runner`: bootstrapped
    from the value after the rollout's last decision, from each truncated episode's
    final observation, and not at all where an episode terminated."""
    p = setup.config.ppo
    last_value = value_of(setup, runner.policy_params, runner.env_state, runner.carry, runner.reset)
    following = next_values(traj.value, last_value, traj.final_value, traj.done)
    return continuous_gae(
        traj.reward, traj.value, following, traj.delta, traj.terminated, traj.done, p.gamma, p.gae_lambda
    )


def rollout_projection_error(traj: Transition, target_stats) -> jax.Array:
    """The encoder's error on a rollout, from the estimates the heads read
    (`net.head_input=projection`: the current one is the last of the stacked): each
    component's mean absolute error against mu in units of its spread over the rollout,
    averaged, in the projection loss's units (`ppo.proj_normalize`)."""
    current = traj.head_input[..., -traj.physics.shape[-1] :]
    return losses.projection_error(current, traj.physics, target_stats, proj_normalize=True)


def _learn(setup: Setup, runner: Runner, traj: Transition, advantages, returns, keys):
    """The PPO epochs on one rollout (`keys`: the heads' and the body's): (params,
    optimiser states, metrics)."""
    p, batch = setup.config.ppo, setup.batch
    flat = jax.tree.map(lambda x: x.reshape((batch,) + x.shape[2:]), (traj, advantages, returns))
    k_heads, k_body = keys
    heads, body = split_params(runner.params)
    opt_state = runner.opt_state
    target_stats = runner.normalizer.get(running.TARGETS)
    if p.anneal_lr:  # from the env steps done, so irregular intervals still end at total_steps
        remaining = jnp.clip(1.0 - runner.substeps / setup.budget, 0.0, 1.0)
        opt_state = losses.scale_learning_rates(p, opt_state, remaining)
    minibatches = batch // p.minibatch_size
    if setup.agent.separate_encoder_update:
        warm = runner.update < p.warmup_updates
        if p.heads_gate > 0:  # the heads wait for an encoder whose estimate of mu they can use
            warm = warm | (rollout_projection_error(traj, target_stats) >= p.heads_gate)
        heads, body, opt_state, metrics = losses.detached_update(
            setup.agent, p, setup.substeps, setup.optimisers, minibatches, heads, body, opt_state, flat, traj,
            target_stats, warm, (k_heads, k_body),
        )  # fmt: skip
        if p.heads_gate > 0:
            metrics["heads_frozen"] = warm.astype(jnp.float32)
    else:
        heads, body, opt_state, metrics = losses.joint_update(
            setup.agent, p, setup.optimisers, minibatches, heads, body, opt_state, flat, target_stats, k_heads,
        )  # fmt: skip
    return join_params(heads, body), opt_state, metrics


def count_substeps(counter: jax.Array, decision_substeps: jax.Array) -> jax.Array:
    """The run's sub-step counter (`Runner.substeps`, int32) after a rollout whose
    decisions held for `decision_substeps` ([T, E] int32, `Transition.substeps`): added as
    integers, exactly; env steps are only reported, as the counter / N."""
    return counter + jnp.sum(decision_substeps, dtype=jnp.int32)


def _rollout_metrics(setup: Setup, traj: Transition, learnt) -> dict[str, jax.Array]:
    """An update's counters and episode statistics, and whether `learnt`
    (`Runner.learnt`) is finite."""
    ended = jnp.sum(traj.done)
    floats = [x for x in jax.tree.leaves(learnt) if jnp.issubdtype(x.dtype, jnp.inexact)]
    return dict(
        # 1 while every parameter and optimiser value is finite (the run stops at the first 0)
        finite_state=jnp.all(jnp.stack([jnp.all(jnp.isfinite(x)) for x in floats])).astype(jnp.float32),
        episodes=ended,
        episode_return=jnp.sum(traj.episode_return) / jnp.maximum(ended, 1),
        episode_length=jnp.sum(traj.episode_length) / jnp.maximum(ended, 1),
        events_per_frame=jnp.mean(traj.events) / setup.substeps,
        dropped_events=jnp.sum(traj.dropped),
        substeps=jnp.sum(traj.substeps),
        env_steps=jnp.sum(traj.substeps) / setup.substeps,
        decisions=jnp.float32(setup.batch),
        performed=jnp.float32(1.0),
    )


def update(setup: Setup, runner: Runner, _=None) -> tuple[Runner, dict[str, jax.Array]]:
    """One PPO update: a rollout, its targets and the epochs on it."""
    runner, traj = rollout(setup, runner)
    advantages, returns = targets(setup, runner, traj)
    key, k_heads, k_body = jax.random.split(runner.key, 3)
    params, opt_state, metrics = _learn(setup, runner, traj, advantages, returns, (k_heads, k_body))
    runner = runner.replace(params=params, opt_state=opt_state, key=key, update=runner.update + 1)
    metrics.update(_rollout_metrics(setup, traj, runner.learnt))
    return runner.replace(substeps=count_substeps(runner.substeps, traj.substeps)), metrics


def update_until(setup: Setup, until, runner: Runner, _=None):
    """An update while fewer than `until` sub-steps are done, else nothing (its metrics
    zero, `performed` 0): a chunk stops at the budget or at the next evaluation point,
    not at its end."""
    # One function object for the shapes and the branch: the cond reuses its trace (an
    # update is most of a chunk's tracing time) and XLA inlines the call.
    performed = jax.jit(partial(update, setup))
    shapes = jax.eval_shape(performed, runner)[1]
    skipped = lambda r: (r, jax.tree.map(lambda s: jnp.zeros(s.shape, s.dtype), shapes))  # noqa: E731
    return jax.lax.cond(runner.substeps < until, performed, skipped, runner)


def chunk_until(setup: Setup, runner: Runner, until):
    """Up to `updates_per_chunk` updates, stopping once `until` sub-steps are done
    (`until`: the budget or an evaluation point before it). The budget is not a constant
    of the program: runs that differ only in `total_steps` share one executable (without
    `ppo.anneal_lr`, whose schedule reads it)."""
    return jax.lax.scan(partial(update_until, setup, until), runner, None, length=setup.config.updates_per_chunk)


def projection_loss(setup: Setup, params: Params, normalizer: Normalizer, traj: Transition) -> jax.Array:
    """The encoder's projection loss on a rollout (detached encoder)."""
    p = setup.config.ppo
    heads, body = split_params(params)
    sequences = decision_sequences(traj, p.proj_sequence)
    target_stats = normalizer.get(running.TARGETS)
    _, metrics = losses.body_loss(setup.agent, p, setup.substeps, body, heads, sequences, target_stats)
    return metrics["projection_loss"]


# ----------------------------------------------------------------------------- evaluation
def evaluate(setup: Setup, policy_params: PolicyParams, key) -> jax.Array:
    """The policy's returns on `eval_episodes` fresh envs with their own seeds, greedy
    unless `eval_deterministic=false`, run until every episode has ended (at most
    `max_decisions` decisions)."""
    policy = make_policy(setup, policy_params, setup.config.eval_deterministic)
    return run_episodes(setup, policy, key, setup.config.eval_episodes, setup.max_decisions)[0]


# ----------------------------------------------------------------------------- the trainer
def runner_template(setup: Setup) -> Runner:
    """A runner's shapes, dtypes and shardings, nothing computed or compiled: what a
    checkpoint restores into."""
    shapes = jax.eval_shape(partial(init_runner, setup), jax.random.PRNGKey(0))
    shardings = runner_shardings(shapes, setup.mesh)
    return jax.tree.map(lambda s, where: jax.ShapeDtypeStruct(s.shape, s.dtype, sharding=where), shapes, shardings)


def make_train(cfg: TrainConfig, observation_transform: Callable[[jax.Array], jax.Array] | None = None) -> Trainer:
    """A run's pieces bound to its `Setup` (see `Trainer`): `init`, `train_chunk`,
    `evaluate` and `projection_loss` jitted, the rest plain functions;
    `observation_transform` as `TrainEnv`'s."""
    setup = make_setup(cfg, observation_transform)
    mesh = setup.mesh
    shardings = jax.tree.map(lambda s: s.sharding, runner_template(setup))
    chunk = jax.jit(
        partial(chunk_until, setup),
        in_shardings=(shardings, replicated(mesh)),
        out_shardings=(shardings, replicated(mesh)),
    )

    def train_chunk(runner: Runner, until=setup.budget):
        """`chunk_until` with `until` (sub-steps) defaulting to the budget."""
        return chunk(runner, jnp.asarray(until, jnp.int32))

    return Trainer(
        init=jax.jit(partial(init_runner, setup), out_shardings=shardings),
        rollout=partial(rollout, setup),
        targets=partial(targets, setup),
        train_chunk=train_chunk,
        projection_loss=jax.jit(partial(projection_loss, setup)),
        evaluate=jax.jit(partial(evaluate, setup)),
        setup=setup,
    )


def episode_decisions(cfg: TrainConfig, max_steps: int) -> int:
    """Decisions enough for the longest episode at the shortest decision interval."""
    n = cfg.sim.substeps
    c = cfg.control
    shortest = (c.max_substeps or n) if c.mode == "fixed" else c.min_substeps
    return -(-max_steps * n // shortest) + 1
