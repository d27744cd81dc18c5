"""Frames per second through the gymnasium host bridge, against plain gymnasium.

    python benchmarks/bridge_throughput.py [env=pong] [num_envs=8,16,32] [decisions=100] [repeats=3]

Plain gymnasium: the same `num_envs` envs (`ALE/Pong-v5`, `frameskip=1`), each frame
stepped and rendered (`rgb_array`) in a Python loop: the emulator's own cost. Bridge:
`jax.jit(jax.vmap(env.step))` of `ceril_jax.sim.make(env)` (N = 4 frames per decision,
84 x 84 grey frames), inside one `lax.scan`, with and without the event camera on top.
Random actions. Figures are medians of `repeats` timings taken in this run.
"""

from __future__ import annotations

import sys
import time
from dataclasses import dataclass

import jax
import jax.numpy as jnp
import numpy as np

from ceril_jax import cli, sim
from ceril_jax import events as ev
from ceril_jax.cli import check
from ceril_jax.sim.gym_bridge import make_host_env, resolve
from ceril_jax.timing import machine, median_seconds


def time_plain(env_id, kwargs, num_envs, frames_per_env, repeats):
    envs = [make_host_env(env_id, render_mode="rgb_array", **kwargs) for _ in range(num_envs)]
    for i, env in enumerate(envs):
        env.reset(seed=i)
    rng = np.random.default_rng(0)

    def run():
        for _ in range(frames_per_env):
            for env in envs:
                _, _, term, trunc, _ = env.step(int(rng.integers(env.action_space.n)))
                env.render()
                if term or trunc:
                    env.reset()

    return num_envs * frames_per_env / median_seconds(run, repeats=repeats)


def time_bridge(env, num_envs, decisions, repeats):
    """Steps only: the reset (ALE reloads its ROM on a seeded reset) is not timed, and
    each timing continues from the state the previous one ended in."""
    base = env.unwrapped

    @jax.jit
    def run(state, key):
        actions = jax.random.randint(key, (decisions, num_envs), 0, base.num_actions)

        def body(carry, action):
            state, checksum = carry
            state = jax.vmap(env.step)(state, action)
            return (state, checksum + jnp.sum(state.obs)), None  # consume every frame

        return jax.lax.scan(body, (state, jnp.float32(0.0)), actions)[0]

    state = jax.jit(jax.vmap(env.reset))(jax.random.split(jax.random.PRNGKey(0), num_envs))
    times = []
    for i in range(repeats + 1):  # the first call compiles
        t0 = time.perf_counter()
        state, checksum = jax.block_until_ready(run(state, jax.random.PRNGKey(i)))
        times.append(time.perf_counter() - t0)
    return num_envs * decisions * base.substeps / float(np.median(times[1:]))


@dataclass(frozen=True)
class Options:
    env: str = "pong"
    """a host-bridged env: `pong` or `gym:<gymnasium id>`"""
    num_envs: tuple[int, ...] = (8, 16, 32)
    """the vector sizes timed, comma-separated"""
    decisions: int = 100
    """decisions (N frames each) per env per timing"""
    repeats: int = 3
    """timings per vector size (their median is printed)"""

    def __post_init__(self):
        check(sim.is_bridged(self.env), "env", self.env, "'pong' or 'gym:<gymnasium id>'")
        for key in ("decisions", "repeats"):
            check(getattr(self, key) >= 1, key, getattr(self, key), "integers >= 1")
        check(bool(self.num_envs) and min(self.num_envs) >= 1, "num_envs", self.num_envs, "integers >= 1")


def main(argv: list[str]) -> int:
    return cli.run(benchmark, Options, __doc__, argv)


def benchmark(args: Options) -> None:
    env_id, kwargs, _ = resolve(args.env)
    print(machine())
    print(f"# {args.env} ({env_id}, {kwargs}): frames per second, medians of {args.repeats}")
    print(
        "| envs | plain gymnasium step + render | bridge | bridge / plain | bridge + events | (bridge + events) / plain |"
    )
    print("|---|---|---|---|---|---|")
    for n in args.num_envs:
        base = sim.make(args.env)
        plain = time_plain(env_id, kwargs, n, args.decisions * base.substeps, args.repeats)
        bridge = time_bridge(base, n, args.decisions, args.repeats)
        events = time_bridge(ev.wrap(sim.make(args.env)), n, args.decisions, args.repeats)
        print(
            f"| {n} | {plain:,.0f} | {bridge:,.0f} | {bridge / plain:.2f} | {events:,.0f} | {events / plain:.2f} |",
            flush=True,
        )


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
