"""Physics + render throughput: ceril_jax (vmapped, jitted) against gymnasium + resize.

    python benchmarks/sim_throughput.py [envs=cartpole,pendulum] [num_envs=64,256,1024,4096] [substeps=5]

Both sides produce grey 64 x 64 frames. ceril_jax: `num_envs` envs stepped together with
N = 5 sub-steps, each sub-step rendered. gymnasium: one env, `render_mode="rgb_array"`
(pygame), then PIL's box resize and grey conversion, one frame per step: the pipeline a
user would write today. Figures are medians of `repeats` timings taken in this run.
"""

from __future__ import annotations

import sys
import time
from dataclasses import dataclass

import jax
import jax.numpy as jnp
import numpy as np
from PIL import Image

from ceril_jax import cli, sim
from ceril_jax.cli import check
from ceril_jax.sim.gym_bridge import make_host_env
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
    env = make_host_env(GYM_IDS[name], render_mode="rgb_array")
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


@dataclass(frozen=True)
class Options:
    """The options the env throughput benchmarks share."""

    envs: tuple[str, ...] = ("cartpole", "pendulum", "mountaincar")
    """the envs timed, comma-separated"""
    num_envs: tuple[int, ...] = (64, 256, 1024, 4096)
    """the vector sizes timed, comma-separated"""
    substeps: int = 5
    """sub-steps N per env step (a frame each)"""
    resolution: int = 64
    """frame height and width"""
    frames: int = 200_000
    """frames per timed JAX call (approx.)"""
    repeats: int = 3
    """timings per pipeline (their median is printed)"""
    gym_seconds: float = 2.0
    """seconds per timed gymnasium repeat"""

    def __post_init__(self):
        for env in self.envs:
            check(env in GYM_IDS, "envs", env, str(sorted(GYM_IDS)))
        for key in ("substeps", "resolution", "frames", "repeats"):
            check(getattr(self, key) >= 1, key, getattr(self, key), "integers >= 1")
        check(bool(self.num_envs) and min(self.num_envs) >= 1, "num_envs", self.num_envs, "integers >= 1")
        check(self.gym_seconds > 0, "gym_seconds", self.gym_seconds, "> 0")


def main(argv: list[str]) -> int:
    return cli.run(benchmark, Options, __doc__, argv)


def benchmark(args: Options) -> None:

    res = (args.resolution, args.resolution)
    print(machine())
    print(f"# {res[0]}x{res[1]} grey frames, N = {args.substeps} sub-steps; medians of {args.repeats}")
    print("| env | pipeline | num_envs | frames/s | ratio to gymnasium |")
    print("|---|---|---|---|---|")
    for name in args.envs:
        gym_fps = time_gym(name, res, args.gym_seconds, args.repeats)
        print(f"| {name} | gymnasium rgb_array + PIL resize | 1 | {gym_fps:,.0f} | 1.0 |", flush=True)
        env = sim.make(name, substeps=args.substeps, resolution=res)
        for n in args.num_envs:
            steps = max(2, args.frames // (n * args.substeps))
            fps = time_jax(env, n, steps, args.repeats)
            print(f"| {name} | ceril_jax physics + render | {n} | {fps:,.0f} | {fps / gym_fps:,.0f}x |", flush=True)


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
