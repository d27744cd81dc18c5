"""Timing helpers of the benchmark scripts (`benchmarks/`): the machine line their
output starts with, and a median wall time."""

from __future__ import annotations

import os
import platform
import time

import jax
import numpy as np


def machine() -> str:
    return f"# {platform.processor() or platform.machine()}, {os.cpu_count()} cores, jax {jax.__version__} on {jax.devices()[0].platform}"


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
