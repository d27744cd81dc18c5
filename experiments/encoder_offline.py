"""The encoder's projection learning on its own, without RL: how fast and how far the
per-component error falls for a given encoder / projection-loss setting.

    python experiments/encoder_offline.py run=runs/NAME [rollouts=10] [steps=300] [lr=1e-3] [trainer key=value ...]
    python experiments/encoder_offline.py policy=controller [epsilon=0.25] [trainer key=value ...]

Collects `rollouts` training rollouts with the policy of a run's `best` checkpoint
(a fixed dataset), then trains a freshly initialised encoder and projection head of the
configuration given by the `key=value` overrides (on top of the run's config: e.g.
`ppo.proj_normalize=true`, `ppo.proj_sequence=8`, `net.integrate=0.99`) with the
trainer's own projection loss on the first 80% of each env's decisions, `lr`, Adam.
With `policy=controller` the dataset needs no run and no encoder: a linear controller on
CartPole's true state (`CONTROLLER`: it balances the pole, as a good policy does; each
action uniform with probability `epsilon`) acts, and the frames and events are those of
`env=cartpole model=ceril` with the overrides, so camera settings (`sim.substeps`,
`sim.height`, `sim.width`, `events.threshold_pos`, ...) can be compared by what an
encoder recovers of the state from them.
The carries are those of the current encoder, streamed over the dataset every 50 steps;
the last 20% are held out. Prints the held-out mean absolute error per component
(x, x_dot, theta, theta_dot for CartPole) and in units of each component's spread.
"""

from __future__ import annotations

import sys
import time
from dataclasses import dataclass
from functools import partial
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import optax
from omegaconf import OmegaConf

from ceril_jax import cli
from ceril_jax import config as C
from ceril_jax.cli import check
from ceril_jax.evaluate import load_run
from ceril_jax.ppo import trainer as T
from ceril_jax.ppo.trainer import ProjectionBatch, make_train

# Push right when 0.05 x + 0.1 x_dot + theta + 0.5 theta_dot > 0: in gymnasium's
# CartPole-v1 it holds the pole for all 500 steps (10 seeds), and for 411 on average with
# a quarter of its actions random.
CONTROLLER = (0.05, 0.1, 1.0, 0.5)


def _as_bytes(where: str, obs, reset, valid, physics) -> tuple:
    if float(obs.max()) > 255:  # counts per bin and pixel, kept as bytes
        raise ValueError(f"{where}: more than 255 events in one pixel and bin; uint8 storage would wrap")
    return obs.astype(jnp.uint8), reset, valid, physics


def collect(run: Path, rollouts: int):
    setup, runner = load_run(run, "best")
    rollout = jax.jit(partial(T.rollout, setup))
    parts = []
    for _ in range(rollouts):
        runner, traj = rollout(runner)
        parts.append(_as_bytes(str(run), traj.obs, traj.reset, traj.valid, traj.physics))
    return [jnp.concatenate(p) for p in zip(*parts)]  # [T, E, ...] each


def collect_controller(cfg: C.TrainConfig, rollouts: int, epsilon: float):
    """`rollouts` x `ppo.num_steps` decisions of `CONTROLLER` (epsilon-random) in the
    trainer's envs at `cfg`, in `collect`'s layout."""
    setup = T.make_setup(cfg)
    runner = jax.jit(partial(T.init_runner, setup))(jax.random.PRNGKey(cfg.seed))
    n, gains = setup.num_envs, jnp.asarray(CONTROLLER)

    def step(carry, _):
        state, reset, key = carry
        key, k_random, k_action, k_reset, k_interval = jax.random.split(key, 5)
        mu = state.info["physics"]
        chosen = (mu @ gains > 0).astype(jnp.int32)
        action = jnp.where(
            jax.random.uniform(k_random, (n,)) < epsilon, jax.random.randint(k_action, (n,), 0, 2), chosen
        )
        obs = T.observe(setup, runner.normalizer, state.obs)
        interval = T.decision_interval(setup, state, k_interval)
        merged, after = setup.vstep(state, action, jax.random.split(k_reset, n), interval)
        return (merged, after.done > 0, key), (obs, reset, state.info["frame_valid"], mu)

    rollout = jax.jit(lambda carry: jax.lax.scan(step, carry, None, length=cfg.ppo.num_steps))
    carry, parts = (runner.env_state, runner.reset, runner.key), []
    for _ in range(rollouts):
        carry, decisions = rollout(carry)
        parts.append(_as_bytes("policy=controller", *decisions))
    return [jnp.concatenate(p) for p in zip(*parts)]


@dataclass(frozen=True)
class Options:
    run: str = ""
    """a trained run's folder (its `best` policy collects the dataset; its config is the base)"""
    policy: str = "run"
    """what acts in the dataset: `run` (the run's best policy) or `controller` (CONTROLLER on CartPole's true state, no run needed)"""
    epsilon: float = 0.25
    """policy=controller: the share of its actions drawn uniformly"""
    rollouts: int = 10
    """training rollouts collected"""
    steps: int = 300
    """the fresh encoder's gradient steps"""
    lr: float = 1e-3
    """its Adam learning rate"""
    minibatch: int = 512
    """decisions per gradient step"""
    overrides: tuple[str, ...] = ()
    """any `python -m ceril_jax.train` key=value, on top of the run's config (the encoder trained)"""

    def __post_init__(self):
        C.check_keys(list(self.overrides))  # a bad key named before the run is looked at
        check(self.policy in ("run", "controller"), "policy", self.policy, "run or controller")
        check(0 <= self.epsilon <= 1, "epsilon", self.epsilon, "a share in [0, 1]")
        check(
            self.policy == "controller" or (bool(self.run) and (Path(self.run) / "config.yaml").exists()),
            "run",
            self.run,
            "a run folder (run=runs/NAME), or policy=controller",
        )
        for key in ("rollouts", "steps", "minibatch"):
            check(getattr(self, key) >= 1, key, getattr(self, key), "integers >= 1")
        cfg = self.config()
        check(cfg.env == "cartpole" or self.policy == "run", "env", cfg.env, "cartpole (policy=controller)")

    def config(self) -> C.TrainConfig:
        """The encoder's (and, with policy=controller, the dataset's) settings."""
        if self.policy == "controller":
            return C.parse(["env=cartpole", "model=ceril", *self.overrides])
        return C.parse(list(self.overrides), base=saved_config(Path(self.run)))


def saved_config(run: Path) -> C.TrainConfig:
    return C.from_dict(OmegaConf.to_container(OmegaConf.load(run / "config.yaml")))


def main(argv: list[str]) -> int:
    return cli.run(benchmark, Options, __doc__, argv, rest="overrides")


def benchmark(args: Options) -> None:
    cfg = args.config()
    if args.policy == "controller":
        obs, reset, valid, physics = collect_controller(cfg, args.rollouts, args.epsilon)
        source = f"controller {CONTROLLER}, epsilon {args.epsilon}"
    else:
        obs, reset, valid, physics = collect(Path(args.run), args.rollouts)
        source = f"{args.run} best policy"
    trainer = make_train(cfg)
    agent, model, K = trainer.model.module, trainer.model, cfg.ppo.proj_sequence
    T, E = reset.shape
    train_t = int(T * 0.8) // K * K
    spread = np.asarray(jnp.std(physics[:train_t].reshape(-1, physics.shape[-1]), 0))
    params = model.init(jax.random.PRNGKey(0), 1)
    optimizer = optax.chain(optax.clip_by_global_norm(cfg.ppo.max_grad_norm), optax.adam(args.lr, eps=1e-5))
    opt_state = optimizer.init(params)

    @jax.jit
    def stream(params):
        """The current encoder over the whole dataset: the carry before every decision and its projection."""

        def step(carry, x):
            o, r, v = x
            out = agent.apply(params, o.astype(jnp.float32), carry, r, v)
            return out.carry, (carry, out.projection)

        return jax.lax.scan(step, model.initial_carry(E), (obs, reset, valid))[1]

    @jax.jit
    def train_step(params, opt_state, carries, key):
        # Minibatch: windows of K consecutive decisions of random envs, the carry before each.
        n = args.minibatch // K
        t = jax.random.randint(key, (n,), 0, train_t // K) * K
        e = jax.random.randint(jax.random.fold_in(key, 1), (n,), 0, E)
        # In a rollout's layout [K, n, ...]; of the carries only the first decision's is read.
        window = lambda x: jax.vmap(lambda ti, ei: jax.lax.dynamic_slice_in_dim(x[:, ei], ti, K, 0), out_axes=1)(t, e)
        first = jax.tree.map(lambda c: jnp.broadcast_to(c[t, e], (K,) + c[t, e].shape), carries)
        mb = ProjectionBatch(
            obs=window(obs).astype(jnp.float32),
            valid=window(valid),
            reset=window(reset),
            physics=window(physics),
            carry=first,
        )
        grads = jax.grad(trainer.projection_loss)(params, {}, mb)  # mu as it is: no target statistics
        updates, opt_state = optimizer.update(grads, opt_state, params)
        return optax.apply_updates(params, updates), opt_state

    key, start = jax.random.PRNGKey(1), time.time()
    print(f"# {source}, {T * E} decisions ({train_t * E} train), overrides {args.overrides}, lr {args.lr}")
    print("| step | s | x | x_dot | theta | theta_dot | (in units of spread) |")
    print("|---|---|---|---|---|---|---|")
    for step in range(args.steps + 1):
        if step % 50 == 0:
            carries, projection = stream(params)
            error = np.abs(np.asarray(projection[train_t:] - physics[train_t:])).reshape(-1, physics.shape[-1]).mean(0)
            cols = " | ".join(f"{v:.4f}" for v in error)
            relative = ", ".join(f"{v:.2f}" for v in error / spread)
            print(f"| {step} | {time.time() - start:.0f} | {cols} | {relative} |", flush=True)
        if step < args.steps:
            key, k = jax.random.split(key)
            params, opt_state = train_step(params, opt_state, carries, k)


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
