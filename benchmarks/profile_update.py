"""Where one PPO update's time goes, op by op: a `jax.profiler` trace of the trainer's chunk.

    python benchmarks/profile_update.py [env=cartpole] [models=ceril] [repeats=2] [top=25] [trainer key=value ...]

At each model's preset (with the overrides given), one update per chunk is compiled and
run twice, then traced `repeats` times. Each XLA op's self time (its span less the ops
nested in it, summed over threads) is attributed from the optimized HLO's `op_name` to a
pass (`forward` / `backward`: the training passes, from JAX's `jvp` / `transpose`
names; `rollout`: everything outside autodiff, which is the rollout, GAE and the
optimiser steps) and a part (the encoder layer `edec_i` / `conv_i` with the op's last
name, the heads, the projection head, or else the op's last name alone: `log`, `sqrt`,
... are the camera and the renderer). Printed: the update's median wall time, the self time by pass,
the largest (pass, part) groups and the largest single ops.
"""

from __future__ import annotations

import collections
import gzip
import json
import re
import sys
import tempfile
from dataclasses import dataclass
from pathlib import Path

import jax

from ceril_jax import cli
from ceril_jax import config as C
from ceril_jax.ppo.trainer import make_train
from ceril_jax.timing import TrainerOptions, machine, median_seconds_chained

# (pattern in the JAX name, whether the op's last name is kept beside it), first match wins.
PARTS = (
    (r"edec_\d+", True),
    (r"conv_\d+", True),
    (r"encoder/dense", False),
    (r"projection", False),
    (r"heads", False),
    (r"encoder", True),
)


def hlo_names(hlo_text: str) -> dict[str, tuple[str, str]]:
    """op -> (its shape, its JAX op_name) from optimized HLO text."""
    names = {}
    for line in hlo_text.splitlines():
        m = re.match(r"\s*(?:ROOT )?%?([\w.\-]+) = (\S+) [\w-]+\(", line)
        if m:
            op_name = re.search(r'op_name="([^"]+)"', line)
            names[m.group(1)] = (m.group(2), op_name.group(1) if op_name else "")
    return names


def self_times(trace_file: Path) -> collections.Counter:
    """Microseconds of each HLO op less the ops nested inside it (a cond in its branches)."""
    events = json.load(gzip.open(trace_file))["traceEvents"]
    by_thread = collections.defaultdict(list)
    for e in events:
        if e.get("ph") == "X" and e.get("args", {}).get("hlo_op"):
            by_thread[e["tid"]].append(e)
    times = collections.Counter()
    for ops in by_thread.values():
        ops.sort(key=lambda e: (e["ts"], -e["dur"]))
        open_ops = []
        for e in ops:
            while open_ops and open_ops[-1]["ts"] + open_ops[-1]["dur"] <= e["ts"]:
                open_ops.pop()
            if open_ops:
                times[open_ops[-1]["name"]] -= e["dur"]
            times[e["name"]] += e["dur"]
            open_ops.append(e)
    return times


def group(op_name: str) -> tuple[str, str]:
    """(pass, part) of an op from its JAX name."""
    phase = "backward" if "transpose(jvp" in op_name else "forward" if "jvp(" in op_name else "rollout"
    last = op_name.rsplit("/", 1)[-1] or "?"
    for pattern, with_last in PARTS:
        m = re.search(pattern, op_name)
        if m:
            return phase, f"{m.group(0)}/{last}" if with_last else m.group(0)
    return phase, last


def profile(cfg: C.TrainConfig, repeats: int, top: int) -> None:
    trainer = make_train(cfg)
    runner = trainer.init(jax.random.PRNGKey(0))
    chunk = jax.jit(trainer.train_chunk).lower(runner).compile()
    names = hlo_names(chunk.as_text())
    runner, _ = jax.block_until_ready(chunk(runner))  # from a state past init
    update_s, runner = median_seconds_chained(chunk, runner, 3)  # (a bridged env's state steps once)
    print(f"update: {update_s:.3f} s (median of 3)")
    with tempfile.TemporaryDirectory() as folder:
        with jax.profiler.trace(folder, create_perfetto_trace=True):
            for _ in range(repeats):
                runner, _ = jax.block_until_ready(chunk(runner))
        times = self_times(next(Path(folder).rglob("*.trace.json.gz")))
    ms = {op: t / repeats / 1e3 for op, t in times.items()}
    total = sum(ms.values())
    groups, phases = collections.Counter(), collections.Counter()
    for op, t in ms.items():
        phase, part = group(names.get(op, ("", ""))[1])
        groups[(phase, part)] += t
        phases[phase] += t
    print(f"traced ops: {total:.0f} ms an update; " + ", ".join(f"{p} {t:.0f} ms" for p, t in phases.most_common()))
    print("| pass | part | ms | share |\n|---|---|---|---|")
    for (phase, part), t in groups.most_common(top):
        print(f"| {phase} | {part} | {t:.1f} | {100 * t / total:.1f}% |")
    print(f"\nlargest ops:\n{'ms':>7}  {'op':<34} {'shape':<36} JAX name")
    for op, t in sorted(ms.items(), key=lambda kv: -kv[1])[:top]:
        shape, op_name = names.get(op, ("?", ""))
        print(f"{t:7.1f}  {op[:34]:<34} {shape[:36]:<36} {op_name[-80:]}")


@dataclass(frozen=True)
class Options(TrainerOptions):
    models: tuple[str, ...] = ("ceril",)
    """the models profiled, comma-separated"""
    repeats: int = 2
    """traced updates"""
    top: int = 25
    """groups and ops printed"""


def main(argv: list[str]) -> int:
    return cli.run(benchmark, Options, __doc__, argv, rest="overrides")


def benchmark(args: Options) -> None:
    configs = args.configs("updates_per_chunk=1")
    print(machine())
    for model, cfg in configs.items():
        print(f"\n# {args.env} / {model} at its preset {' '.join(args.overrides)}")
        profile(cfg, args.repeats, args.top)


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
