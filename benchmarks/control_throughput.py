"""Training throughput of event-triggered against fixed-interval control, optionally beside another checkout.

    python benchmarks/control_throughput.py [env=cartpole] [repeats=5] [rounds=2] [baseline=DIR] [trainer key=value ...]

`model=ceril` at the env's preset with N = 5 sub-steps per decision interval (as
benchmarks/reactivity.py trains it) and the overrides given, one update per chunk, for
each control mode: `control.mode=fixed` (a decision every N sub-steps) and
`control.mode=events` (a decision once `control.min_events` events arrived, within 1-N
sub-steps). The chunk is compiled and run once, then timed `repeats` times, each call
from the runner the last one returned. Printed per mode: decisions/s and env steps/s of
the update (an event-triggered decision holds for fewer sub-steps, so it covers fewer env
steps), their medians, and events / fixed.

With `baseline=DIR` (a checkout of another commit, e.g. the one before the one-step
trigger: `git worktree add /tmp/pretrigger 1e770db^`), each mode is timed in
subprocesses, this tree and DIR in turn for `rounds` rounds, so both see the same
state of the machine.
"""

from __future__ import annotations

import json
import sys
import time
from dataclasses import dataclass
from pathlib import Path

from ceril_jax import cli
from ceril_jax.cli import check

ROOT = Path(__file__).resolve().parent.parent
MODES = {"fixed": ["control.mode=fixed"], "events": ["control.mode=events", "control.min_substeps=1"]}
N = 5
WORKER = "--worker"


def config_words(env: str, mode: str, overrides: list[str]) -> list[str]:
    return [f"env={env}", "model=ceril", f"sim.substeps={N}", "updates_per_chunk=1", *MODES[mode], *overrides]


def time_mode(env: str, mode: str, overrides: list[str], repeats: int) -> dict:
    """Decisions/s and env steps/s of one mode's update in this process's ceril_jax."""
    import jax
    import jax.numpy as jnp
    import numpy as np

    from ceril_jax import config as C
    from ceril_jax.ppo.trainer import make_train

    cfg = C.parse(config_words(env, mode, overrides))
    trainer = make_train(cfg)
    # `until` given: the default of a checkout before it was fixed did not reach the program.
    chunk = lambda runner: trainer.train_chunk(runner, jnp.int32(cfg.total_steps * cfg.sim.substeps))  # noqa: E731
    runner = jax.block_until_ready(chunk(trainer.init(jax.random.PRNGKey(0)))[0])  # compiled
    times, steps = [], []
    for _ in range(repeats):
        t0 = time.perf_counter()
        runner, metrics = jax.block_until_ready(chunk(runner))
        times.append(time.perf_counter() - t0)
        steps.append(float(np.sum(metrics["env_steps"])))
    decisions = trainer.config.ppo.num_envs * trainer.config.ppo.num_steps
    return dict(
        mode=mode,
        decisions_per_s=float(np.median([decisions / t for t in times])),
        env_steps_per_s=float(np.median([s / t for s, t in zip(steps, times)])),
        substeps_per_decision=float(np.median(steps)) * N / decisions,
    )


def worker(tree: Path, env: str, mode: str, overrides: list[str], repeats: int) -> dict:
    from ceril_jax.timing import run_in_checkout

    return run_in_checkout(tree, [__file__, WORKER, mode, env, str(repeats), *overrides])


@dataclass(frozen=True)
class Options:
    env: str = "cartpole"
    """the env (`model=ceril` at its preset, N = 5)"""
    repeats: int = 5
    """timed updates per mode and round"""
    rounds: int = 2
    """alternations of the modes (and trees)"""
    baseline: str = ""
    """another checkout, timed in turn with this tree ("": this tree alone)"""
    overrides: tuple[str, ...] = ()
    """any `python -m ceril_jax.train` key=value, for both modes (checked on this tree before anything is timed)"""

    def __post_init__(self):
        from ceril_jax import config as C

        for mode in MODES:
            C.parse(config_words(self.env, mode, list(self.overrides)))
        check(self.repeats >= 1 and self.rounds >= 1, "repeats/rounds", (self.repeats, self.rounds), ">= 1")
        check(not self.baseline or Path(self.baseline).is_dir(), "baseline", self.baseline, "a checkout's folder")


def main(argv: list[str]) -> int:
    return cli.run(benchmark, Options, __doc__, argv, rest="overrides")


def benchmark(args: Options) -> None:
    import numpy as np

    from ceril_jax.timing import machine

    print(machine())
    print(
        f"# {args.env} / ceril, N = {N}, {' '.join(args.overrides)} medians of {args.repeats} updates x {args.rounds}"
    )
    print("| tree | mode | decisions/s | env steps/s | sub-steps per decision |")
    print("|---|---|---|---|---|")
    trees = (
        {"this tree": ROOT} if not args.baseline else {args.baseline: Path(args.baseline).resolve(), "this tree": ROOT}
    )
    results = {(t, m): [] for t in trees for m in MODES}
    for _ in range(args.rounds):
        for tree, path in trees.items():
            for mode in MODES:
                results[(tree, mode)].append(worker(path, args.env, mode, args.overrides, args.repeats))
    for tree in trees:
        medians = {}
        for mode in MODES:
            rs = results[(tree, mode)]
            medians[mode] = {k: float(np.median([r[k] for r in rs])) for k in rs[0] if k != "mode"}
            m = medians[mode]
            print(
                f"| {tree} | {mode} | {m['decisions_per_s']:,.0f} | {m['env_steps_per_s']:,.0f} "
                f"| {m['substeps_per_decision']:.2f} |"
            )
        e, f = medians["events"], medians["fixed"]
        print(
            f"| {tree} | events / fixed | {e['decisions_per_s'] / f['decisions_per_s']:.2f}x "
            f"| {e['env_steps_per_s'] / f['env_steps_per_s']:.2f}x | |"
        )


if __name__ == "__main__":
    if sys.argv[1:2] == [WORKER]:  # one mode timed in this process (the parent reads its last line)
        print(json.dumps(time_mode(sys.argv[3], sys.argv[2], sys.argv[5:], int(sys.argv[4]))))
    else:
        sys.exit(main(sys.argv[1:]))
