"""Timing helpers of the benchmark scripts (`benchmarks/`): the machine line their
output starts with, a median wall time, the machine's matmul rate and a model's FLOP
count beside it, and the options of the scripts that time the trainer."""

from __future__ import annotations

import dataclasses
import json
import os
import platform
import subprocess
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import jax
import numpy as np


def machine() -> str:
    """The line a benchmark's output starts with: the CPU (`provenance.cpu`), cores, JAX and backend."""
    from ceril_jax.provenance import cpu

    return (
        f"# {platform.machine()} {cpu()}, {os.cpu_count()} cores, jax {jax.__version__} on {jax.devices()[0].platform}"
    )


def median_seconds(fn, *args, repeats: int, warmup: bool = True) -> float:
    """Median wall time of `fn(*args)` (blocked until ready), after one untimed call."""
    if warmup:
        jax.block_until_ready(fn(*args))
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        jax.block_until_ready(fn(*args))
        times.append(time.perf_counter() - t0)
    return float(np.median(times))


def median_seconds_chained(fn, state, repeats: int) -> tuple[float, object]:
    """Median wall time of `state, *_ = fn(state)` called `repeats` times in a row, each
    call from the state the last one returned (a host-bridged env's state can be
    stepped once), and the last state."""
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        state = jax.block_until_ready(fn(state))[0]
        times.append(time.perf_counter() - t0)
    return float(np.median(times)), state


def matmul_gflops(n=2048, repeats=5):
    """This machine's rate on a jitted n x n float32 matmul (the best of `repeats`), GFLOP/s."""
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
    flops, c_prev = (
        0.0,
        cin + (1 if getattr(enc, "integrate", 0.0) else 0),
    )  # the event integral is one more input channel
    for (ho, wo, c), k in zip(stack_shapes(h, w, enc.channels, enc.kernels, enc.strides), enc.kernels):
        flops += 2 * ho * wo * k * k * c_prev * c * bins
        c_prev = c
    if hasattr(enc, "features"):
        flops += 2 * ho * wo * c_prev * enc.features
    return flops


def run_in_checkout(tree: Path, argv: list[str]) -> dict:
    """`python *argv` with the checkout `tree`'s ceril_jax (another commit, timed beside
    this one): the JSON object its output ends with."""
    environ = dict(os.environ, PYTHONPATH=str(tree))
    out = subprocess.run([sys.executable, *argv], env=environ, cwd=tree, capture_output=True, text=True)
    if out.returncode != 0:
        raise RuntimeError(f"{tree}: {out.stderr[-2000:]}")
    return json.loads(out.stdout.strip().splitlines()[-1])


@dataclass(frozen=True)
class TrainerOptions:
    """The options every benchmark that times the trainer takes (`cli.run(..., rest="overrides")`)."""

    env: str = "cartpole"
    """the env every model is timed on"""
    models: tuple[str, ...] = ()
    """the models timed, comma-separated"""
    overrides: tuple[str, ...] = ()
    """any `python -m ceril_jax.train` key=value, for every model's config (checked before anything is timed)"""

    def __post_init__(self):
        from ceril_jax import config as C

        for model in self.models:
            C._check(model in C.MODELS, "models", model, str(list(C.MODELS)))
        try:  # a word that is no key of the trainer's nor of the benchmark's
            C.check_keys(list(self.overrides))
        except ValueError as e:
            own = [f.name for f in dataclasses.fields(self) if f.name != "overrides"]
            raise ValueError(f"{e}; or this benchmark's own keys {own}") from None
        self.configs()  # a bad value is named now, before anything is built

    def config(self, model: str, *fixed: str):
        """`model`'s config: `env`, `model`, then `fixed` keys, then the overrides."""
        from ceril_jax.config import parse

        return parse([f"env={self.env}", f"model={model}", *fixed, *self.overrides])

    def configs(self, *fixed: str) -> dict:
        """Every model's config (see `config`)."""
        return {m: self.config(m, *fixed) for m in self.models}
