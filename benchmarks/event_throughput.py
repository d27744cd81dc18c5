"""Physics + render + event synthesis throughput: ceril_jax against gymnasium + NumPy ESIM.

    python benchmarks/event_throughput.py [envs=cartpole] [num_envs=64,256,1024,4096] [capacity=2048]

ceril_jax: `num_envs` event-camera envs (`ceril_jax.events.wrap`) stepped together, N = 5
sub-steps of 64 x 64 grey frames each, giving the count volume (what the EDeNN reads),
and optionally the time-sorted event list too. The reference pipeline: gymnasium
`render_mode="rgb_array"`, PIL grey + box resize, and a vectorised NumPy simulator with
ESIM's rule (every threshold crossing an event, times interpolated, sorted) written
below. Medians of `repeats` timings in this run.
"""

from __future__ import annotations

import sys
import time
from dataclasses import dataclass

import jax
import jax.numpy as jnp
import numpy as np
import sim_throughput
from PIL import Image
from sim_throughput import GYM_IDS, random_actions, time_jax

from ceril_jax import cli, sim
from ceril_jax import events as ev
from ceril_jax.cli import check
from ceril_jax.sim.gym_bridge import make_host_env
from ceril_jax.timing import machine


class NumpyESIM:
    """ESIM's per-pixel rule, vectorised over pixels with NumPy; returns sorted events."""

    def __init__(self, frame, c_pos=0.2, c_neg=0.2, eps=1e-3):
        self.eps, self.c_pos, self.c_neg = eps, c_pos, c_neg
        self.ref = np.log(eps + frame)

    def step(self, frame_prev, frame, t0, t1):
        L0, L1 = np.log(self.eps + frame_prev), np.log(self.eps + frame)
        diff = L1 - self.ref
        pol = np.where(diff >= 0, 1, -1)
        c = np.where(diff >= 0, self.c_pos, self.c_neg)
        n = np.floor(np.abs(diff) / c).astype(np.int64)
        ys, xs = np.nonzero(n)
        counts = n[ys, xs]
        owner = np.repeat(np.arange(len(counts)), counts)
        k = np.arange(owner.size) - np.repeat(np.cumsum(counts) - counts, counts) + 1
        y, x = ys[owner], xs[owner]
        level = self.ref[y, x] + pol[y, x] * k * c[y, x]
        t = t0 + (level - L0[y, x]) / (L1[y, x] - L0[y, x]) * (t1 - t0)
        self.ref = self.ref + pol * n * c
        order = np.argsort(t, kind="stable")
        return x[order], y[order], t[order], pol[y, x][order]


def time_reference(name, resolution, seconds, repeats):
    env = make_host_env(GYM_IDS[name], render_mode="rgb_array")
    env.reset(seed=0)
    grey = lambda: (
        np.asarray(Image.fromarray(env.render()).convert("L").resize(resolution[::-1], Image.BOX), np.float32) / 255.0
    )
    prev, t = grey(), 0.0
    esim = NumpyESIM(prev)
    rates, n_events = [], 0
    for _ in range(repeats):
        frames, t0 = 0, time.perf_counter()
        while time.perf_counter() - t0 < seconds:
            _, _, terminated, truncated, _ = env.step(env.action_space.sample())
            cur = grey()
            n_events += len(esim.step(prev, cur, t, t + 0.02)[0])
            prev, t, frames = cur, t + 0.02, frames + 1
            if terminated or truncated:
                env.reset()
        rates.append(frames / (time.perf_counter() - t0))
    env.close()
    return float(np.median(rates))


def make_event_run(env, num_envs, steps):
    @jax.jit
    def run(key):
        k_reset, k_act = jax.random.split(key)
        state = jax.vmap(env.reset)(jax.random.split(k_reset, num_envs))
        actions = random_actions(env.unwrapped, k_act, (steps, num_envs))

        def body(carry, action):
            state, checksum = carry
            state = jax.vmap(env.step)(state, action)
            checksum = checksum + jnp.sum(state.obs)
            if env.capacity:  # consume the list too, so that it is computed
                checksum = checksum + jnp.sum(state.info["events"].t.frac)
            return (state, checksum), None

        return jax.lax.scan(body, (state, jnp.float32(0.0)), actions)[0][1]

    return run


@dataclass(frozen=True)
class Options(sim_throughput.Options):
    capacity: int = 2048
    """event-list slots per env step (0: volume only)"""

    def __post_init__(self):
        super().__post_init__()
        check(self.capacity >= 0, "capacity", self.capacity, "integers >= 0")


def main(argv: list[str]) -> int:
    return cli.run(benchmark, Options, __doc__, argv)


def benchmark(args: Options) -> None:

    res = (args.resolution, args.resolution)
    print(machine())
    print(f"# {res[0]}x{res[1]} grey frames, N = {args.substeps}, C = 0.2; medians of {args.repeats}")
    print("| env | pipeline | num_envs | frames/s | ratio to reference |")
    print("|---|---|---|---|---|")
    for name in args.envs:
        ref_fps = time_reference(name, res, args.gym_seconds, args.repeats)
        print(f"| {name} | gymnasium render + PIL resize + NumPy ESIM | 1 | {ref_fps:,.0f} | 1.0 |", flush=True)
        base = sim.make(name, substeps=args.substeps, resolution=res)
        variants = [("volume", ev.wrap(base))]
        if args.capacity:
            variants.append((f"volume + list ({args.capacity} slots)", ev.wrap(base, capacity=args.capacity)))
        for n in args.num_envs:
            for label, env in variants:
                steps = max(2, args.frames // (n * args.substeps))
                fps = time_jax(env, n, steps, args.repeats, make_event_run)
                print(
                    f"| {name} | ceril_jax physics + render + events, {label} | {n} | {fps:,.0f} | {fps / ref_fps:,.0f}x |",
                    flush=True,
                )


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
