"""What the JAX envs buy a gymnasium user: event frames of CartPole from `ceril_jax.gym`
against the same frames made the conventional way, side by side in one run.

    python benchmarks/gym_export.py [envs=1,64] [decisions=2000] [repeats=3] [sb3_updates=0]

(a) the CPU pipeline of `benchmarks/train_throughput.py` (`GymEventFrames`: gymnasium's
CartPole-v1 at N sub-steps of tau / N, each rendered by pygame, cropped, greyed and
resized with PIL, ESIM's per-pixel rule in NumPy), in gymnasium's `SyncVectorEnv`;
(b) `gymnasium.make_vec("ceril_jax/CartPole-v1", obs="event_frame")`, the same frame
geometry, N and thresholds (the `naturecnn_e` preset at the `ceril` preset's N), one
jitted, vmapped step for all envs.

The env side alone: random actions, decisions/s (all envs together), medians of
`repeats` timings after a warm-up. With stable-baselines3 installed and
`sb3_updates=U`, SB3's PPO with its NatureCNN learns U updates on each pipeline
(`train_throughput.sb3_ppo`'s settings, the single envs in SB3's DummyVecEnv), decisions/s.
"""

from __future__ import annotations

import importlib.util
import os
import sys
import time
from dataclasses import dataclass
from pathlib import Path

from ceril_jax import cli
from ceril_jax.cli import check

os.environ.setdefault("SDL_VIDEODRIVER", "dummy")  # headless: gymnasium's pygame draws off-screen
sys.path.insert(0, str(Path(__file__).resolve().parent))

import gymnasium as gym  # noqa: E402
import numpy as np  # noqa: E402
from train_throughput import GymEventFrames, sb3_config  # noqa: E402

import ceril_jax.gym  # noqa: E402, F401  (registers ceril_jax/<id>)
from ceril_jax import config as C  # noqa: E402
from ceril_jax.timing import machine  # noqa: E402


def settings() -> C.TrainConfig:
    """The comparison's settings: CartPole `naturecnn_e` at the `ceril` preset's N."""
    return sb3_config(C.parse(["env=cartpole", "model=ceril"]))


def ceril_kwargs(cfg: C.TrainConfig) -> dict:
    """`ceril_jax/CartPole-v1`'s options for the frames `GymEventFrames(cfg)` makes."""
    s, e = cfg.sim, cfg.events
    return dict(
        obs="event_frame",
        substeps=s.substeps,
        resolution=(s.height, s.width),
        crop=tuple(s.crop),
        threshold_pos=e.threshold_pos,
        threshold_neg=e.threshold_neg,
    )


def pipelines(cfg: C.TrainConfig, num_envs: int) -> dict:
    """Both pipelines' vector envs of `num_envs` envs."""
    return {
        "gymnasium + NumPy ESIM": gym.vector.SyncVectorEnv([lambda: GymEventFrames(cfg) for _ in range(num_envs)]),
        "ceril_jax.gym": gym.make_vec("ceril_jax/CartPole-v1", num_envs=num_envs, **ceril_kwargs(cfg)),
    }


def env_rate(envs, decisions: int, repeats: int, seed: int = 0) -> float:
    """Decisions/s of `envs` under random actions (all envs' decisions), the median of
    `repeats` timings of `decisions` decisions each, after one untimed step."""
    envs.reset(seed=seed)
    envs.action_space.seed(seed)
    envs.step(envs.action_space.sample())  # compiles the JAX step
    steps = max(1, decisions // envs.num_envs)
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        for _ in range(steps):
            envs.step(envs.action_space.sample())
        times.append(time.perf_counter() - t0)
    return steps * envs.num_envs / float(np.median(times))


def sb3_rate(cfg: C.TrainConfig, make_env, updates: int) -> float:
    """Decisions/s of SB3 PPO + NatureCNN learning `updates` updates on `make_env`'s
    envs, after one untimed update."""
    from stable_baselines3.common.env_util import make_vec_env
    from train_throughput import sb3_ppo

    model, venv = sb3_ppo(cfg)
    venv.close()
    model.set_env(make_vec_env(make_env, n_envs=cfg.ppo.num_envs, seed=cfg.seed))
    per_update = cfg.ppo.num_envs * cfg.ppo.num_steps
    model.learn(per_update)
    t0 = time.perf_counter()
    model.learn(updates * per_update, reset_num_timesteps=False)
    return updates * per_update / (time.perf_counter() - t0)


@dataclass(frozen=True)
class Options:
    envs: tuple[int, ...] = (1, 64)
    """vector sizes of the env-side timing, comma-separated"""
    decisions: int = 2000
    """decisions per timing (all envs)"""
    repeats: int = 3
    """timings per pipeline (their median is printed)"""
    sb3_updates: int = 0
    """SB3 PPO updates per pipeline (0: none)"""

    def __post_init__(self):
        check(bool(self.envs) and min(self.envs) >= 1, "envs", self.envs, "integers >= 1")
        for key, low in (("decisions", 1), ("repeats", 1), ("sb3_updates", 0)):
            check(getattr(self, key) >= low, key, getattr(self, key), f"integers >= {low}")


def main(argv: list[str]) -> int:
    return cli.run(benchmark, Options, __doc__, argv)


def benchmark(args: Options) -> None:
    cfg = settings()
    s = cfg.sim
    print(machine())
    print(f"# CartPole event frames {s.height} x {s.width}, N = {s.substeps}, crop {tuple(s.crop)}, random actions")
    print("| envs | gymnasium + NumPy ESIM decisions/s | ceril_jax.gym decisions/s | ratio |")
    print("|---|---|---|---|")
    for n in args.envs:
        rates = {}
        for name, envs in pipelines(cfg, n).items():
            rates[name] = env_rate(envs, args.decisions, args.repeats)
            envs.close()
        a, b = rates.values()
        print(f"| {n} | {a:,.0f} | {b:,.0f} | {b / a:.1f}x |", flush=True)
    if args.sb3_updates:
        if importlib.util.find_spec("stable_baselines3") is None:
            print("stable-baselines3 is not installed (pip install '.[bench]'): no SB3 timing")
            return
        ours = lambda: gym.make("ceril_jax/CartPole-v1", **ceril_kwargs(cfg))  # noqa: E731
        theirs = sb3_rate(cfg, lambda: GymEventFrames(cfg), args.sb3_updates)
        mine = sb3_rate(cfg, ours, args.sb3_updates)
        print(
            f"SB3 PPO + NatureCNN, {cfg.ppo.num_envs} envs x {cfg.ppo.num_steps}: gymnasium + NumPy ESIM {theirs:,.0f}, "
        )
        print(f"ceril_jax.gym {mine:,.0f} decisions/s ({mine / theirs:.1f}x)")


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
