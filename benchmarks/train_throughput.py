"""End-to-end training throughput (decisions/s) of every model on CartPole at defaults (or with overrides).

    python benchmarks/train_throughput.py [--models ceril state] [--updates 4] [key=value ...]

Times jitted chunks of PPO updates (rollout with physics, rendering, events and the
encoder; GAE; all epochs) after compilation, and prints beside them the FLOP rate the
encoder achieves (its multiply-adds counted from the layer shapes: one forward pass per
decision in the rollout, and about three forward passes' worth for each training pass
over it) and this machine's matmul FLOP rate measured in the same run, so the gap to the
hardware shows. (XLA's own cost analysis counts a loop body once, so it is not used.)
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


def encoder_flops(cfg, model) -> float:
    """Forward FLOPs of one sample's encoder pass (convs over every bin, then Dense)."""
    from ceril_jax.nets.edec import stack_shapes

    if model.module.encoder is None:
        return 0.0
    enc = model.module.encoder
    shape = model.obs_shape
    bins, (h, w, cin) = (shape[0], shape[1:]) if len(shape) == 4 else (1, shape)
    flops, c_prev = 0.0, cin + (1 if getattr(enc, "integrate", 0.0) else 0)  # the event integral is one more input channel
    for (ho, wo, c), k in zip(stack_shapes(h, w, enc.channels, enc.kernels, enc.strides), enc.kernels):
        flops += 2 * ho * wo * k * k * c_prev * c * bins
        c_prev = c
    if hasattr(enc, "features"):
        flops += 2 * ho * wo * c_prev * enc.features
    return flops


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--env", default="cartpole")
    parser.add_argument("--models", nargs="+", default=list(C.MODELS))
    parser.add_argument("--updates", type=int, default=3, help="updates per timed chunk")
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("overrides", nargs="*", help="config overrides (key=value) for every model, as the trainer's CLI")
    args = parser.parse_args()
    print(machine())
    print(f"# matmul (2048^3): {matmul_gflops():.0f} GFLOP/s")
    print("| model | decisions/s | compile s | encoder GFLOP/s | settings |")
    print("|---|---|---|---|---|")
    for model in args.models:
        cfg = C.parse([f"env={args.env}", f"model={model}", f"updates_per_chunk={args.updates}", *args.overrides])
        trainer = make_train(cfg)
        runner = trainer.init(jax.random.PRNGKey(0))
        t0 = time.perf_counter()
        compiled = trainer.train_chunk.lower(runner).compile()
        compile_s = time.perf_counter() - t0
        split = trainer.model.module.separate_encoder_update
        passes = 1 + 3 * (cfg.ppo.proj_epochs if split else cfg.ppo.epochs)
        flops_per_decision = passes * encoder_flops(cfg, trainer.model)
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
        settings = f"{p.num_envs} envs x {p.num_steps}, N={s.substeps}, {s.height}x{s.width}, epochs {p.epochs}" + (f", projection epochs {p.proj_epochs}" if split else "")
        print(f"| {model} | {decisions / dt:,.0f} | {compile_s:.0f} | {flops_per_decision * decisions / dt / 1e9:.1f} | {settings} |", flush=True)


if __name__ == "__main__":
    main()
