"""End-to-end training throughput (decisions/s) of every model on CartPole at defaults.

    python benchmarks/train_throughput.py [--models ceril state] [--updates 4]

Times jitted chunks of PPO updates (rollout with physics, rendering, events and the
encoder; GAE; all epochs) after compilation, and prints beside them the FLOP rate the
compiled program achieves (XLA's cost analysis of the chunk / its time) and this
machine's matmul FLOP rate measured in the same run, so the gap to the hardware shows.
stable-baselines3 is not a dependency; when it is installed, its PPO + NatureCNN on
gymnasium-rendered event frames could be timed beside (not implemented here: it is not
installed on the development machine).
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import time

os.environ.setdefault("JAX_PLATFORMS", "cpu")

import jax
import jax.numpy as jnp
import numpy as np

from ceril_jax import config as C
from ceril_jax.ppo.trainer import make_train
from common import machine


def matmul_gflops(n=2048, repeats=5):
    a = jax.random.normal(jax.random.PRNGKey(0), (n, n))
    f = jax.jit(lambda a: a @ a)
    f(a).block_until_ready()
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        f(a).block_until_ready()
        times.append(time.perf_counter() - t0)
    return 2 * n**3 / min(times) / 1e9


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--env", default="cartpole")
    parser.add_argument("--models", nargs="+", default=list(C.MODELS))
    parser.add_argument("--updates", type=int, default=3, help="updates per timed chunk")
    parser.add_argument("--repeats", type=int, default=3)
    args = parser.parse_args()
    print(machine())
    print(f"# matmul (2048^3): {matmul_gflops():.0f} GFLOP/s")
    print("| model | decisions/s | compile s | program GFLOP/s (XLA cost analysis) | settings |")
    print("|---|---|---|---|---|")
    for model in args.models:
        cfg = C.parse([f"env={args.env}", f"model={model}", f"updates_per_chunk={args.updates}"])
        trainer = make_train(cfg)
        runner = trainer.init(jax.random.PRNGKey(0))
        t0 = time.perf_counter()
        compiled = trainer.train_chunk.lower(runner).compile()
        compile_s = time.perf_counter() - t0
        cost = compiled.cost_analysis()
        cost = cost[0] if isinstance(cost, (list, tuple)) else cost
        flops = float(cost.get("flops", float("nan"))) if cost else float("nan")
        runner, _ = compiled(runner)
        jax.block_until_ready(runner)
        times = []
        for _ in range(args.repeats):
            t0 = time.perf_counter()
            runner, m = compiled(runner)
            jax.block_until_ready(m)
            times.append(time.perf_counter() - t0)
        dt = float(np.median(times))
        decisions = args.updates * cfg.ppo.num_envs * cfg.ppo.num_steps
        p, s = cfg.ppo, cfg.sim
        settings = f"{p.num_envs} envs x {p.num_steps}, N={s.substeps}, {s.height}x{s.width}, epochs {p.epochs}"
        print(f"| {model} | {decisions / dt:,.0f} | {compile_s:.0f} | {flops / dt / 1e9:.1f} | {settings} |", flush=True)


if __name__ == "__main__":
    main()
