"""Data-parallel scaling: decisions/s of the training program on 1, 2 and 4 devices.

    python benchmarks/scaling.py [models=state,ceril] [devices=1,2,4] [updates=2] [trainer key=value ...]

Each device count runs in its own process on forced host devices
(`XLA_FLAGS=--xla_force_host_platform_device_count=4`, CPU), at the CartPole preset with
the same global env batch, and times jitted chunks of PPO updates after compilation (as
`train_throughput.py` does). On a CPU the devices share the cores, so the speed-up is
bounded by the core count: the efficiency printed is the speed-up over
min(devices, cores). Where JAX finds an accelerator, the same program is timed once more
on it (all of its devices), with the device named.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
from dataclasses import dataclass

from ceril_jax import cli
from ceril_jax.cli import check
from ceril_jax.timing import TrainerOptions

WORKER = "--worker"


def worker(model: str, devices: int, updates: int, overrides: list[str]) -> None:
    import jax
    from train_throughput import time_ceril_jax

    from ceril_jax import config as C

    cfg = C.parse(["env=cartpole", f"model={model}", f"updates_per_chunk={updates}", f"devices={devices}", *overrides])
    result = time_ceril_jax(cfg, repeats=3)
    print(
        "RESULT "
        + json.dumps(
            dict(
                decisions_per_s=result["decisions_per_s"],
                compile_s=result["compile_s"],
                device=f"{jax.devices()[0].device_kind} x {len(jax.devices()[: devices or None])}",
                num_envs=cfg.ppo.num_envs,
            )
        )
    )


def run_worker(model, devices, updates, overrides, env) -> dict | None:
    done = subprocess.run(
        [sys.executable, __file__, WORKER, model, str(devices), str(updates), *overrides],
        env=env,
        capture_output=True,
        text=True,
    )
    if done.returncode != 0:
        print(f"  {model} on {devices} device(s) failed: {done.stderr.strip().splitlines()[-1]}")
        return None
    return json.loads(done.stdout.split("RESULT ", 1)[1])


@dataclass(frozen=True)
class Options(TrainerOptions):
    models: tuple[str, ...] = ("state", "ceril")
    """the models timed, comma-separated"""
    devices: tuple[int, ...] = (1, 2, 4)
    """the device counts, comma-separated (forced host devices)"""
    updates: int = 2
    """PPO updates per timed chunk"""

    def __post_init__(self):
        super().__post_init__()
        check(bool(self.devices) and min(self.devices) >= 1, "devices", self.devices, "integers >= 1")


def main(argv: list[str]) -> int:
    return cli.run(benchmark, Options, __doc__, argv, rest="overrides")


def benchmark(args: Options) -> None:
    from ceril_jax.timing import machine

    print(machine())
    overrides = [f"env={args.env}", *args.overrides]
    here = os.path.dirname(os.path.abspath(__file__))
    flags = f"--xla_force_host_platform_device_count={max(args.devices)}"
    base = {**os.environ, "PYTHONPATH": here + os.pathsep + os.environ.get("PYTHONPATH", "")}
    cpu = {**base, "JAX_PLATFORMS": "cpu", "XLA_FLAGS": f"{os.environ.get('XLA_FLAGS', '')} {flags}".strip()}
    cores = os.cpu_count() or 1
    probe = subprocess.run(
        [sys.executable, "-c", "import jax; print(jax.default_backend())"], env=base, capture_output=True, text=True
    )
    accelerator = probe.stdout.strip() not in ("cpu", "")
    print(f"{'model':<8} {'devices':<26} {'decisions/s':>12} {'speed-up':>9} {'efficiency':>10} {'compile s':>10}")
    for model in args.models:
        one = None
        for n in args.devices:
            r = run_worker(model, n, args.updates, overrides, cpu)
            if r is None:
                continue
            one = one or (r["decisions_per_s"] if n == 1 else None)
            speedup = r["decisions_per_s"] / one if one else float("nan")
            efficiency = speedup / min(n, cores)
            print(
                f"{model:<8} {'cpu, ' + str(n) + ' forced':<26} {r['decisions_per_s']:>12.0f} {speedup:>8.2f}x "
                f"{efficiency:>10.2f} {r['compile_s']:>10.1f}"
            )
        if accelerator:
            r = run_worker(model, 0, args.updates, overrides, base)
            if r is not None:
                ratio = r["decisions_per_s"] / one if one else float("nan")
                print(
                    f"{model:<8} {r['device']:<26} {r['decisions_per_s']:>12.0f} {ratio:>8.2f}x {'':>10} {r['compile_s']:>10.1f}"
                )


if __name__ == "__main__":
    if len(sys.argv) > 1 and sys.argv[1] == WORKER:
        worker(sys.argv[2], int(sys.argv[3]), int(sys.argv[4]), sys.argv[5:])
    else:
        sys.exit(main(sys.argv[1:]))
