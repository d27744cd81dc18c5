"""What the JAX envs buy a gymnasium user: event frames of CartPole from `ceril_jax.gym`
against the same frames made the conventional way, side by side in one run.

    python benchmarks/gym_export.py [envs=1,64] [decisions=2000] [repeats=3] [sb3_updates=0]
                                    [learn_minutes=0] [eval_every=5] [eval_episodes=5] [out=docs/gym_export]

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

With `learn_minutes=M`, the same SB3 PPO learns on each pipeline, one after the other,
for M minutes of training wall time (its evaluations not counted), with a greedy
evaluation (`eval_episodes` episodes of that pipeline's own env, seeds of their own)
after every `eval_every` updates: evaluation return against training wall time and env
steps, as a table and the plot `<out>.png`, the rows in `<out>.json`.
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
    from train_throughput import sb3_ppo

    model, _ = sb3_ppo(cfg, make_env)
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
    learn_minutes: float = 0.0
    """SB3 PPO learns on each pipeline for this many minutes of training wall time (0: not run)"""
    eval_every: int = 5
    """SB3 updates between greedy evaluations while it learns"""
    eval_episodes: int = 5
    """episodes per evaluation"""
    out: str = "docs/gym_export"
    """the learning curves' prefix: `<out>.png` and `<out>.json`"""

    def __post_init__(self):
        check(bool(self.envs) and min(self.envs) >= 1, "envs", self.envs, "integers >= 1")
        for key, low in (("decisions", 1), ("repeats", 1), ("sb3_updates", 0), ("eval_every", 1), ("eval_episodes", 1)):
            check(getattr(self, key) >= low, key, getattr(self, key), f"integers >= {low}")
        check(self.learn_minutes >= 0, "learn_minutes", self.learn_minutes, ">= 0")


def main(argv: list[str]) -> int:
    return cli.run(benchmark, Options, __doc__, argv)


def sb3_learning(cfg: C.TrainConfig, make_env, seconds: float, eval_every: int, episodes: int) -> list[dict]:
    """SB3 PPO + NatureCNN learning on `make_env`'s envs for `seconds` of training wall
    time, a greedy evaluation after every `eval_every` updates: one row per evaluation."""
    from stable_baselines3.common.env_util import make_vec_env
    from stable_baselines3.common.evaluation import evaluate_policy
    from train_throughput import sb3_ppo

    model, _ = sb3_ppo(cfg, make_env)
    evaluation = make_vec_env(make_env, n_envs=1, seed=cfg.seed + 1000)
    chunk = eval_every * cfg.ppo.num_envs * cfg.ppo.num_steps
    rows, trained = [], 0.0
    while trained < seconds:
        t0 = time.perf_counter()
        model.learn(chunk, reset_num_timesteps=False)
        trained += time.perf_counter() - t0
        mean, std = evaluate_policy(model, evaluation, n_eval_episodes=episodes, deterministic=True)
        rows.append(dict(wall_s=trained, env_steps=int(model.num_timesteps), mean_return=float(mean), std=float(std)))
        print(f"  {trained:7.0f} s {model.num_timesteps:>9,} env steps: return {mean:.1f}", flush=True)
    return rows


def learning(cfg: C.TrainConfig, args: Options) -> None:
    """Both pipelines' learning curves: printed, `<out>.json` and `<out>.png`."""
    import json

    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from ceril_jax import plots

    makers = {
        "gymnasium + NumPy ESIM": lambda: GymEventFrames(cfg),
        "ceril_jax.gym": lambda: gym.make("ceril_jax/CartPole-v1", **ceril_kwargs(cfg)),
    }
    curves = {}
    for name, make_env in makers.items():
        print(f"# SB3 PPO + NatureCNN learning on {name}, {args.learn_minutes:g} min", flush=True)
        curves[name] = sb3_learning(cfg, make_env, 60 * args.learn_minutes, args.eval_every, args.eval_episodes)
    print("| pipeline | evaluations | env steps | best return (at s) | last return |")
    print("|---|---|---|---|---|")
    for name, rows in curves.items():
        best = max(rows, key=lambda r: r["mean_return"])
        print(
            f"| {name} | {len(rows)} | {rows[-1]['env_steps']:,} | {best['mean_return']:.1f} ({best['wall_s']:.0f} s) "
            f"| {rows[-1]['mean_return']:.1f} |"
        )
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.with_suffix(".json").write_text(json.dumps(curves, indent=1) + "\n")
    fig, axes = plt.subplots(1, 2, figsize=(10, 3.6), dpi=110)
    for name, rows in curves.items():
        returns = [r["mean_return"] for r in rows]
        axes[0].plot([r["wall_s"] / 60 for r in rows], returns, "o-", ms=3, label=name)
        axes[1].plot([r["env_steps"] for r in rows], returns, "o-", ms=3, label=name)
    axes[0].set(xlabel="training wall time (min)", ylabel="greedy evaluation return")
    axes[1].set(xlabel="env steps (decisions)", ylabel="greedy evaluation return")
    for ax in axes:
        ax.grid(alpha=0.3)
        ax.legend(fontsize=8)
    fig.suptitle("SB3 PPO + NatureCNN on CartPole event frames", fontsize=10)
    plots.write_png(fig, out.with_suffix(".png"))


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
    if not (args.sb3_updates or args.learn_minutes):
        return
    if importlib.util.find_spec("stable_baselines3") is None:
        print("stable-baselines3 is not installed (pip install '.[bench]'): no SB3 timing or learning")
        return
    if args.sb3_updates:
        ours = lambda: gym.make("ceril_jax/CartPole-v1", **ceril_kwargs(cfg))  # noqa: E731
        theirs = sb3_rate(cfg, lambda: GymEventFrames(cfg), args.sb3_updates)
        mine = sb3_rate(cfg, ours, args.sb3_updates)
        print(
            f"SB3 PPO + NatureCNN, {cfg.ppo.num_envs} envs x {cfg.ppo.num_steps}: gymnasium + NumPy ESIM {theirs:,.0f}, "
            f"ceril_jax.gym {mine:,.0f} decisions/s ({mine / theirs:.1f}x)"
        )
    if args.learn_minutes:
        learning(cfg, args)


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
