"""An encoder trained before any run, for a run to start from (`init_encoder=`).

    python experiments/pretrain_encoder.py [env=cartpole] [seeds=10,11] [steps=400000]
                                           [out=FILE] [runs=runs/pretrain] [key=value ...]

Trains `model=ceril` at the env's preset (with the trainer's `key=value` words on top)
with its heads frozen at init for the whole run (`ppo.warmup_updates` past the last
update): the policy stays the initial, near-uniform one, and only the encoder and
projection head learn, from the projection loss (no reward). One run per seed, one after
the other, each starting from the encoder the one before it ended with, into
`runs/<env>_ceril/seed<S>/`; the last run's encoder is written to `out`
(`ceril_jax.encoder_file`; by default `<env>_ceril.encoder` in the package's assets,
where `init_encoder=<env>_ceril.encoder` finds it). The seeds must be outside the tuning (0-2) and held-out
(100-104) sets: a run that starts from this encoder has seen none of their episodes. The
env steps spent here are not counted in the runs that start from the file: a recipe that
uses one says so (`docs/RESULTS.md`).
"""

from __future__ import annotations

import sys
from dataclasses import dataclass, field
from pathlib import Path

from ceril_jax import cli, encoder_file
from ceril_jax import config as C
from ceril_jax import train as T
from ceril_jax.evaluate import load_run
from ceril_jax.ppo.trainer import split_params
from ceril_jax.table import SEED_SETS


@dataclass(frozen=True)
class Options:
    env: str = "cartpole"
    """a pure-JAX env (cartpole, pendulum, mountaincar)"""
    seeds: tuple[int, ...] = (10, 11)
    """the pretraining runs' seeds, outside the tuning and held-out sets"""
    steps: int = 400_000
    """env steps of each run"""
    out: str = ""
    """the encoder file written (empty: `<env>_ceril.encoder` in `ceril_jax/assets/`)"""
    runs: str = "runs/pretrain"
    """where the pretraining runs' folders go (a finished one is kept and reused)"""
    overrides: tuple[str, ...] = field(default_factory=tuple)
    """trainer `key=value` words on top of the preset (every word that is none of the above)"""

    def __post_init__(self):
        cli.check(self.env in C.PURE_ENVS, "env", self.env, str(list(C.PURE_ENVS)))
        reserved = set(SEED_SETS["tuning"]) | set(SEED_SETS["held-out"])
        cli.check(
            bool(self.seeds) and not reserved & set(self.seeds),
            "seeds",
            self.seeds,
            f"seeds outside {sorted(reserved)}",
        )
        cli.check(self.steps > 0, "steps", self.steps, "> 0")


def pretrain(opts: Options) -> int:
    body, folders = None, []
    for seed in opts.seeds:
        folder = Path(opts.runs) / f"{opts.env}_ceril" / f"seed{seed}"
        argv = [
            f"env={opts.env}", "model=ceril", f"seed={seed}", f"total_steps={opts.steps}", f"out={folder}",
            "ppo.warmup_updates=1000000000", "eval_points=1", "tb_video_decisions=0", *opts.overrides,
        ]  # fmt: skip
        if body is not None:
            argv.append(f"init_encoder={folders[-1] / 'encoder'}")
        try:
            cfg = C.parse(argv)  # bad words fail here, before anything is trained
        except ValueError as e:
            raise cli.UsageError(str(e)) from None
        if not (folder / "eval.json").exists():
            T.run(cfg)
        _, runner = load_run(folder, "latest")
        body = split_params(runner.params)[1]
        encoder_file.save(folder / "encoder", body, opts.env, "ceril")
        folders.append(folder)
        print(f"[pretrain] {folder}: projection-only, {opts.steps:,} env steps", file=sys.stderr)
    out = Path(opts.out or encoder_file.ASSETS / f"{opts.env}_ceril.encoder")
    out.parent.mkdir(parents=True, exist_ok=True)
    encoder_file.save(out, body, opts.env, "ceril")
    print(f"[pretrain] wrote {out} ({out.stat().st_size / 1e3:.0f} kB) from {folders[-1]}")
    return 0


def main(argv: list[str]) -> int:
    return cli.run(pretrain, Options, __doc__, argv, rest="overrides")


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
