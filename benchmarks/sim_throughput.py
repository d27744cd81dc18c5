"""Physics + render throughput: ceril_jax (vmapped, jitted) against gymnasium + resize.

    python benchmarks/sim_throughput.py [--env cartpole] [--num-envs 64 256 1024 4096]

Both sides produce grey 64 x 64 frames. ceril_jax: `num_envs` envs stepped together with
N = 5 sub-steps, each sub-step rendered. gymnasium: one env, `render_mode="rgb_array"`
(pygame), then PIL's box resize and grey conversion, one frame per step: the pipeline a
user would write today. Figures are medians of `--repeats` timings taken in this run.
"""

from __future__ import annotations

import argparse
import time

import gymnasium as gym
import jax
import jax.numpy as jnp
import numpy as np
from PIL import Image

from ceril_jax import sim
from ceril_jax.timing import machine, median_seconds

GYM_IDS = {"cartpole": "CartPole-v1", "pendulum": "Pendulum-v1", "mountaincar": "MountainCar-v0"}


def random_actions(env, key, shape):
    if env.discrete:
        return jax.random.randint(key, shape, 0, env.num_actions)
    return jax.random.uniform(key, shape + (1,), minval=-2.0, maxval=2.0)


def make_jax_run(env, num_envs: int, steps: int):
    @jax.jit
    def run(key):
        k_reset, k_act = jax.random.split(key)
        state = jax.vmap(env.reset)(jax.random.split(k_reset, num_envs))
        actions = random_actions(env, k_act, (steps, num_envs))

        def body(carry, action):
            state, checksum = carry
            state = jax.vmap(env.step)(state, action)
            # Consume every frame so that XLA cannot drop the rendering.
            return (state, checksum + jnp.sum(state.obs)), None

        return jax.lax.scan(body, (state, jnp.float32(0.0)), actions)[0][1]

    return run


def time_jax(env, num_envs, steps, repeats, make_run=None):
    """Frames per second of `make_run(env, num_envs, steps)` (default: physics + render)."""
    run = (make_run or make_jax_run)(env, num_envs, steps)
    seconds = median_seconds(run, jax.random.PRNGKey(0), repeats=repeats)
    return num_envs * steps * env.unwrapped.substeps / seconds


def time_gym(name, resolution, seconds, repeats):
    env = gym.make(GYM_IDS[name], render_mode="rgb_array")
    env.reset(seed=0)
    env.render()
    rates = []
    for _ in range(repeats):
        frames, t0 = 0, time.perf_counter()
        while time.perf_counter() - t0 < seconds:
            _, _, terminated, truncated, _ = env.step(env.action_space.sample())
            grey = Image.fromarray(env.render()).convert("L").resize(resolution[::-1], Image.BOX)
            np.asarray(grey, dtype=np.float32) / 255.0
            frames += 1
            if terminated or truncated:
                env.reset()
        rates.append(frames / (time.perf_counter() - t0))
    env.close()
    return float(np.median(rates))


def throughput_parser(description: str) -> argparse.ArgumentParser:
    """The options the env throughput benchmarks share."""
    parser = argparse.ArgumentParser(description=description)
    parser.add_argument("--env", nargs="+", default=["cartpole", "pendulum", "mountaincar"], choices=sorted(GYM_IDS))
    parser.add_argument("--num-envs", nargs="+", type=int, default=[64, 256, 1024, 4096])
    parser.add_argument("--substeps", type=int, default=5)
    parser.add_argument("--resolution", type=int, default=64)
    parser.add_argument("--frames", type=int, default=200_000, help="frames per timed JAX call (approx.)")
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--gym-seconds", type=float, default=2.0, help="seconds per timed gymnasium repeat")
    return parser


def main():
    args = throughput_parser(__doc__.splitlines()[0]).parse_args()

    res = (args.resolution, args.resolution)
    print(machine())
    print(f"# {res[0]}x{res[1]} grey frames, N = {args.substeps} sub-steps; medians of {args.repeats}")
    print("| env | pipeline | num_envs | frames/s | ratio to gymnasium |")
    print("|---|---|---|---|---|")
    for name in args.env:
        gym_fps = time_gym(name, res, args.gym_seconds, args.repeats)
        print(f"| {name} | gymnasium rgb_array + PIL resize | 1 | {gym_fps:,.0f} | 1.0 |", flush=True)
        env = sim.make(name, substeps=args.substeps, resolution=res)
        for n in args.num_envs:
            steps = max(2, args.frames // (n * args.substeps))
            fps = time_jax(env, n, steps, args.repeats)
            print(f"| {name} | ceril_jax physics + render | {n} | {fps:,.0f} | {fps / gym_fps:,.0f}x |", flush=True)


if __name__ == "__main__":
    main()
