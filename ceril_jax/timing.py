"""Timing helpers of the benchmark scripts (`benchmarks/`): the machine line their
output starts with, a median wall time, and the options of the scripts that time the
trainer."""

from __future__ import annotations

import argparse
import json
import os
import platform
import subprocess
import sys
import time
from pathlib import Path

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


def run_in_checkout(tree: Path, argv: list[str]) -> dict:
    """`python *argv` with the checkout `tree`'s ceril_jax (another commit, timed beside
    this one): the JSON object its output ends with."""
    environ = dict(os.environ, PYTHONPATH=str(tree))
    out = subprocess.run([sys.executable, *argv], env=environ, cwd=tree, capture_output=True, text=True)
    if out.returncode != 0:
        raise RuntimeError(f"{tree}: {out.stderr[-2000:]}")
    return json.loads(out.stdout.strip().splitlines()[-1])


def trainer_parser(description: str, models: list[str], raw: bool = True) -> argparse.ArgumentParser:
    """A benchmark's parser with the options every trainer benchmark takes: `--env`,
    `--models` (checked against the model names) and trailing `key=value` overrides."""
    from ceril_jax.config import MODELS

    formatter = argparse.RawDescriptionHelpFormatter if raw else argparse.HelpFormatter
    parser = argparse.ArgumentParser(description=description, formatter_class=formatter)
    parser.add_argument("--env", default="cartpole")
    parser.add_argument(
        "--models",
        nargs="+",
        default=models,
        choices=list(MODELS),
        help="models to time (key=value overrides go before --models: it takes every word after it)",
    )
    parser.add_argument("overrides", nargs="*", help="config overrides (key=value) for every model")
    return parser


def trainer_configs(parser: argparse.ArgumentParser, args, *fixed: str) -> dict:
    """Every model's config (`--env`, `--models`, then `fixed` keys, then the overrides),
    all parsed before anything is timed: a bad override is the parser's error, naming it."""
    from ceril_jax.config import parse

    try:
        return {m: parse([f"env={args.env}", f"model={m}", *fixed, *args.overrides]) for m in args.models}
    except ValueError as e:
        parser.error(str(e))
