"""End-to-end training throughput (decisions/s) of every model on CartPole at defaults (or with overrides).

    python benchmarks/train_throughput.py [models=ceril,state] [updates=3] [sb3=true|false] [dense=true] [trainer key=value ...]

Times jitted chunks of PPO updates (rollout with physics, rendering, events and the
encoder; GAE; all epochs) after compilation, and prints beside them the FLOP rate the
encoder achieves (its multiply-adds counted from the layer shapes, as if dense: one
forward pass per decision in the rollout, and about three forward passes' worth for
each training pass over it) and this machine's matmul FLOP rate measured in the same
run, so the gap to the hardware shows. (XLA's own cost analysis counts a loop body once,
so it is not used.) The event models' first layer is block-sparse by default, so their
rate is a dense-equivalent one; `dense=true` times each of them again right after with
`net.sparse_blocks=0` and prints the ratio.

When stable-baselines3 is installed (`pip install .[bench]`), the same run is timed
beside it: SB3's PPO with its stock NatureCNN on event frames that a conventional CPU
pipeline makes from gymnasium's own CartPole-v1 (`GymEventFrames`: N sub-steps of tau / N,
each rendered by pygame, cropped, greyed and resized with PIL, ESIM event counts in
NumPy), with the same envs, rollout length, epochs, minibatch, heads and PPO constants,
and N of the ceril preset. ceril_jax's `naturecnn_e` is timed again at SB3's NatureCNN
widths (32-64-64) and that N, and the ratios are printed (marked where a model's N
differs).
"""

from __future__ import annotations

import dataclasses
import importlib.util
import os
import sys
import time
from dataclasses import dataclass

os.environ.setdefault("SDL_VIDEODRIVER", "dummy")  # headless: gymnasium's pygame draws off-screen

import gymnasium as gym
import jax
import numpy as np
from PIL import Image

from ceril_jax import cli
from ceril_jax import config as C
from ceril_jax.cli import check
from ceril_jax.events.simulator import EventConfig
from ceril_jax.nets import ENCODER_OPTIONS
from ceril_jax.ppo.trainer import make_train
from ceril_jax.sim import render as R
from ceril_jax.sim.gym_bridge import make_host_env
from ceril_jax.timing import TrainerOptions, encoder_flops, machine, matmul_gflops, median_seconds

SB3_NATURECNN_CHANNELS = (32, 64, 64)  # stable_baselines3.common.torch_layers.NatureCNN


class GymEventFrames(gym.Wrapper):
    """gymnasium's CartPole-v1 seen by an event camera, the way a CPU pipeline would do it.

    One step is one decision: N sub-steps of tau / N (the Euler step ceril_jax's CartPole
    takes), each rendered by gymnasium (pygame, 600 x 400), cropped to `sim.crop`, greyed
    (BT.601) and resized (antialiased bilinear) with PIL; ESIM's per-pixel rule in NumPy
    (an event per threshold crossed of the log intensity, the reference following).
    Observation: uint8 [2, H, W] counts of positive and negative events in the decision.
    """

    def __init__(self, cfg: C.TrainConfig):
        s, e = cfg.sim, cfg.events
        env = make_host_env("CartPole-v1", render_mode="rgb_array", max_episode_steps=500 * s.substeps)
        env.unwrapped.tau /= s.substeps
        super().__init__(env)
        self.substeps, self.size = s.substeps, (s.width, s.height)
        screen = (env.unwrapped.screen_width, env.unwrapped.screen_height)
        rows, cols = R.Viewport(s.height, s.width, screen, s.crop).screen_slices()
        self.box = (cols.start, rows.start, cols.stop, rows.stop)  # PIL's (left, upper, right, lower)
        self.thresholds = np.array([e.threshold_pos, e.threshold_neg], np.float32)[:, None, None]
        self.observation_space = gym.spaces.Box(0, 255, (2, s.height, s.width), np.uint8)

    def _log_intensity(self):
        rgb = Image.fromarray(self.env.render())
        grey = np.asarray(rgb.crop(self.box).convert("L").resize(self.size, Image.BILINEAR), np.float32) / 255.0
        return np.log(EventConfig.log_eps + grey)

    def reset(self, **kwargs):
        _, info = self.env.reset(**kwargs)
        self.reference = self._log_intensity()
        return np.zeros(self.observation_space.shape, np.uint8), info

    def step(self, action):
        counts, reward = np.zeros(self.observation_space.shape, np.float32), 0.0
        for _ in range(self.substeps):
            _, r, terminated, truncated, info = self.env.step(action)
            reward += r / self.substeps
            diff = self._log_intensity() - self.reference
            polarity = np.stack([diff > 0, diff < 0])
            crossed = np.floor(np.abs(diff) / self.thresholds) * polarity
            counts += crossed
            self.reference += crossed[0] * self.thresholds[0] - crossed[1] * self.thresholds[1]
            if terminated or truncated:
                break
        return np.minimum(counts, 255).astype(np.uint8), reward, terminated, truncated, info


def time_ceril_jax(cfg: C.TrainConfig, repeats: int) -> dict:
    """Decisions/s of jitted chunks of `cfg.updates_per_chunk` updates, after compilation."""
    trainer = make_train(cfg)
    runner = trainer.init(jax.random.PRNGKey(0))
    t0 = time.perf_counter()
    compiled = jax.jit(trainer.train_chunk).lower(runner).compile()
    compile_s = time.perf_counter() - t0
    runner, metrics = jax.block_until_ready(compiled(runner))  # untimed: from a state past init
    seconds = median_seconds(compiled, runner, repeats=repeats, warmup=False)
    decisions = cfg.updates_per_chunk * cfg.ppo.num_envs * cfg.ppo.num_steps
    return dict(
        decisions_per_s=decisions / seconds,
        compile_s=compile_s,
        trainer=trainer,
        events_per_frame=float(np.mean(metrics["events_per_frame"])),
    )


def sb3_config(ceril: C.TrainConfig, *overrides: str) -> C.TrainConfig:
    """The settings of the SB3 comparison: CartPole's `naturecnn_e` preset (PPO constants,
    frames) at the `ceril` config's sub-steps per decision, so that both pipelines render
    the same frames per decision; then `overrides`."""
    return C.parse(["env=cartpole", "model=naturecnn_e", f"sim.substeps={ceril.sim.substeps}", *overrides])


def sb3_ppo(cfg: C.TrainConfig, make_env=None):
    """SB3's PPO with its NatureCNN on `make_env`'s envs (default: `GymEventFrames(cfg)`),
    at `cfg`'s envs, rollout length, epochs, minibatch, heads and PPO constants: (model,
    its vectorised envs)."""
    from stable_baselines3 import PPO
    from stable_baselines3.common.env_util import make_vec_env

    p, hidden = cfg.ppo, list(cfg.net.hidden)
    venv = make_vec_env(make_env or (lambda: GymEventFrames(cfg)), n_envs=p.num_envs, seed=cfg.seed)
    model = PPO(
        "CnnPolicy",
        venv,
        learning_rate=p.lr,
        n_steps=p.num_steps,
        batch_size=p.minibatch_size,
        n_epochs=p.epochs,
        gamma=p.gamma,
        gae_lambda=p.gae_lambda,
        clip_range=p.clip,
        ent_coef=p.ent_coef,
        vf_coef=p.vf_coef,
        max_grad_norm=p.max_grad_norm,
        normalize_advantage=p.normalize_advantages,
        seed=cfg.seed,
        device="cpu",
        # Event counts are read raw, as ceril_jax's naturecnn_e reads them (not / 255).
        policy_kwargs=dict(
            features_extractor_kwargs=dict(features_dim=cfg.net.features),
            net_arch=dict(pi=hidden, vf=hidden),
            normalize_images=False,
        ),
    )
    return model, venv


def time_sb3(cfg: C.TrainConfig, repeats: int) -> float:
    """Decisions/s of SB3 PPO + NatureCNN on `GymEventFrames`, `cfg.updates_per_chunk`
    updates per timing, after one untimed update; the PPO settings are `cfg`'s."""
    model, venv = sb3_ppo(cfg)
    p = cfg.ppo
    per_update = p.num_envs * p.num_steps
    model.learn(per_update)
    # reset_num_timesteps=False: each call runs `updates_per_chunk` more updates from where the last stopped
    seconds = median_seconds(
        lambda: model.learn(cfg.updates_per_chunk * per_update, reset_num_timesteps=False),
        repeats=repeats,
        warmup=False,
    )
    venv.close()
    return cfg.updates_per_chunk * per_update / seconds


def time_gym_frames(cfg: C.TrainConfig, decisions: int = 300) -> tuple[float, float]:
    """One `GymEventFrames` env alone, random actions (the pipeline's own cost):
    decisions/s and events per frame (sub-step)."""
    env, rng = GymEventFrames(cfg), np.random.default_rng(cfg.seed)
    env.reset(seed=cfg.seed)
    events = 0.0
    t0 = time.perf_counter()
    for _ in range(decisions):
        obs, _, terminated, truncated, _ = env.step(int(rng.integers(2)))
        events += float(obs.sum())
        if terminated or truncated:
            env.reset()
    return decisions / (time.perf_counter() - t0), events / (decisions * cfg.sim.substeps)


def settings(cfg: C.TrainConfig, split: bool) -> str:
    p, s = cfg.ppo, cfg.sim
    return f"{p.num_envs} envs x {p.num_steps}, N={s.substeps}, {s.height}x{s.width}, epochs {p.epochs}" + (
        f", projection epochs {p.proj_epochs}" if split else ""
    )


@dataclass(frozen=True)
class Options(TrainerOptions):
    models: tuple[str, ...] = tuple(C.MODELS)
    """the models timed, comma-separated"""
    updates: int = 3
    """updates per timed chunk"""
    repeats: int = 3
    """timed chunks per model (their median is printed)"""
    sb3: bool = True
    """time stable-baselines3 beside, when it is installed (CartPole only)"""
    dense: bool = False
    """also time each event model with a dense first layer (net.sparse_blocks=0), side by side"""

    def __post_init__(self):
        super().__post_init__()
        check(self.updates >= 1 and self.repeats >= 1, "updates/repeats", (self.updates, self.repeats), ">= 1")


def main(argv: list[str]) -> int:
    return cli.run(benchmark, Options, __doc__, argv, rest="overrides")


def benchmark(args: Options) -> None:
    configs = args.configs(f"updates_per_chunk={args.updates}")
    sb3 = args.sb3 and args.env == "cartpole" and importlib.util.find_spec("stable_baselines3") is not None
    print(machine())
    print(f"# matmul (2048^3): {matmul_gflops():.0f} GFLOP/s")
    print("| model | decisions/s | compile s | encoder GFLOP/s (dense-equivalent) | settings |")
    print("|---|---|---|---|---|")
    rates, dense_ratios, timed = {}, {}, {}
    for model, cfg in configs.items():
        variants = [(model, cfg)]
        if args.dense and "sparse_blocks" in ENCODER_OPTIONS[model] and cfg.net.sparse_blocks:
            dense = dataclasses.replace(cfg, net=dataclasses.replace(cfg.net, sparse_blocks=0))
            variants.append((f"{model} (dense first layer)", dense))
        for name, variant in variants:
            result = time_ceril_jax(variant, args.repeats)
            trainer, rates[name], timed[name] = result["trainer"], result["decisions_per_s"], variant
            split = trainer.model.module.separate_encoder_update
            passes = 1 + 3 * (variant.ppo.proj_epochs if split else variant.ppo.epochs)
            gflops = passes * encoder_flops(variant, trainer.model) * rates[name] / 1e9
            print(
                f"| {name} | {rates[name]:,.0f} | {result['compile_s']:.0f} | {gflops:.1f} | {settings(variant, split)} |",
                flush=True,
            )
        if len(variants) == 2:
            dense_ratios[model] = rates[model] / rates[variants[1][0]]
    for model, ratio in dense_ratios.items():
        print(f"# {model}: block-sparse / dense first layer: {ratio:.2f}x")
    if not sb3:
        print(
            "# stable-baselines3 side by side: not run ("
            + (
                "sb3=false"
                if not args.sb3
                else "CartPole only"
                if args.env != "cartpole"
                else "not installed: pip install .[bench]"
            )
            + ")"
        )
        return
    wide = ",".join(map(str, SB3_NATURECNN_CHANNELS))
    cfg = sb3_config(
        configs.get("ceril") or args.config("ceril", f"updates_per_chunk={args.updates}"),
        f"updates_per_chunk={args.updates}",
        *args.overrides,
        f"net.channels=[{wide}]",
    )
    substeps = cfg.sim.substeps
    wide_result = time_ceril_jax(cfg, args.repeats)
    rates["naturecnn_e (32-64-64)"], timed["naturecnn_e (32-64-64)"] = wide_result["decisions_per_s"], cfg
    print(
        f"| naturecnn_e (32-64-64) | {rates['naturecnn_e (32-64-64)']:,.0f} | | | {settings(cfg, False)}, SB3's NatureCNN widths |",
        flush=True,
    )
    import stable_baselines3
    import torch

    sb3_rate = time_sb3(cfg, args.repeats)
    print(
        f"| SB3 PPO + NatureCNN, gymnasium event frames | {sb3_rate:,.0f} | | | {settings(cfg, False)}; "
        f"stable-baselines3 {stable_baselines3.__version__}, torch {torch.__version__} ({torch.get_num_threads()} threads) |"
    )
    alone, gym_events = time_gym_frames(cfg)
    print(f"# GymEventFrames alone (one env, random actions, no learning): {alone:,.0f} decisions/s")
    print(
        f"# events per frame: GymEventFrames {gym_events:.1f} (random actions), "
        f"ceril_jax {wide_result['events_per_frame']:.1f} (naturecnn_e's rollouts, the chunk before the timed ones)"
    )
    for name, rate in rates.items():
        n = timed[name].sim.substeps
        other = "" if n == substeps else f" (N = {n} against SB3's {substeps}: not the same frames per decision)"
        print(f"# {name} / SB3: {rate / sb3_rate:.1f}x{other}")


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
