"""Train an agent: `python -m ceril_jax.train env=cartpole model=ceril seed=0 out=runs/NAME`.

Writes to `out`: config.yaml, metrics.csv (one row per update), TensorBoard scalars
(tb/), orbax checkpoints (checkpoints/, best/), evals.json, eval.json and curve.png.
Without `out=` a new folder `runs/<env>_<model>_<n>` is numbered; a folder that already
holds a run is refused. `resume=runs/NAME` continues from the last good checkpoint;
SIGINT / SIGTERM save one and exit; a NaN loss or a full disk stops the run, naming the
update or the file, with the last good checkpoint kept (ceril_jax.run_folder).

`seeds=0,1,2` (instead of `seed=`) trains those seeds in one program, vmapped over the
seeds, into `out/seed<S>/` each (pure-JAX envs, one device); a seed's folder resumes on
its own (`resume=out/seed<S>`).
"""

from __future__ import annotations

import dataclasses
import json
import os
import signal
import sys
import time
from pathlib import Path

import jax
import numpy as np

from ceril_jax import cli, compile_cache, encoder_file, sim, viz
from ceril_jax import config as C
from ceril_jax.ppo.devices import check, mesh_devices
from ceril_jax.run_folder import DiskFullError, RunFolderError, RunRecord, check_fresh, numbered_folder


def seconds_since_start() -> float:
    """Wall seconds since this process started: the command's start, the interpreter
    and the imports included (Linux's /proc; elsewhere since this module was imported)."""
    try:
        ticks = int(Path("/proc/self/stat").read_text().rsplit(")", 1)[1].split()[19])
        return float(Path("/proc/uptime").read_text().split()[0]) - ticks / os.sysconf("SC_CLK_TCK")
    except (OSError, ValueError, IndexError):
        return time.perf_counter() - _IMPORTED


_IMPORTED = time.perf_counter()


def _coordinated(cfg: C.TrainConfig) -> bool:
    """Whether this process is one of several (then the run folder is never numbered)."""
    return bool(cfg.distributed.coordinator or os.environ.get("JAX_COORDINATOR_ADDRESS"))


def load_config(argv: list[str]) -> C.TrainConfig:
    """The CLI config, or for `resume=DIR` the saved one with the `C.RESUMABLE` overrides;
    without `out=`, a new numbered folder `runs/<env>_<model>_<n>` (one process only)."""
    resume = [a.split("=", 1)[1] for a in argv if a.startswith("resume=")]  # the last one wins, as for any key
    from ceril_jax.ppo.trainer import check_run_options

    if not resume or not resume[-1]:
        cfg = C.parse(argv)
        check_run_options(cfg)  # before anything is written
        if not cfg.out and not _coordinated(cfg):
            cfg = dataclasses.replace(cfg, out=str(numbered_folder(Path("runs"), f"{cfg.env}_{cfg.model}")))
        return cfg

    folder = resume[-1]
    path = Path(folder) / "config.yaml"
    if not path.exists():
        raise RunFolderError(f"resume={folder!r} is invalid: {path} does not exist")
    try:
        saved = C.load_saved(path)
    except ValueError as e:
        raise RunFolderError(f"resume={folder!r} is invalid: {e}") from None
    extra = [a for a in argv if not a.startswith("resume=")]
    for a in extra:
        key = a.split("=", 1)[0]
        if key not in C.RESUMABLE:
            raise ValueError(
                f"{key}={a.split('=', 1)[-1]!r} cannot change on resume (it would change the run's program or numbers): "
                f"allowed keys on resume are {list(C.RESUMABLE)}; start a new run with a new out= instead"
            )
    cfg = C.parse(extra, base=saved)
    check_run_options(cfg)
    return dataclasses.replace(cfg, resume=folder, out=folder)


def nonfinite(metrics: dict, learnt) -> tuple[int, str] | None:
    """The first update of a chunk (its index) with a non-finite metric or non-finite
    parameters, statistics or optimiser state (the update's own check, its metric
    `finite_state`), and what went non-finite (the leaves of `learnt`, one run's
    `Runner.learnt` after the chunk, named on this path only); None when all is finite."""
    performed = int(np.sum(metrics.get("performed", 1)))  # the updates past the budget are zeros
    metrics = {k: np.asarray(v)[:performed] for k, v in metrics.items()}
    bad = {k: np.flatnonzero(~np.isfinite(np.asarray(v, np.float64))) for k, v in metrics.items()}
    bad = {f"metric {k}": int(v[0]) for k, v in bad.items() if v.size}
    state = np.flatnonzero(np.asarray(metrics.get("finite_state", np.ones(performed))) == 0)
    if state.size:
        broken = [
            jax.tree_util.keystr(path, simple=True, separator="/")
            for path, x in jax.tree_util.tree_flatten_with_path(jax.device_get(learnt))[0]
            if np.issubdtype(np.asarray(x).dtype, np.inexact) and not np.all(np.isfinite(x))
        ]
        named = f", e.g. {', '.join(broken[:3])}" if broken else ""
        bad[f"parameters or optimiser state{named}"] = int(state[0])
    if not bad:
        return None
    first = min(bad.values())
    return first, "; ".join(k for k, v in bad.items() if v == first)


def run(cfg: C.TrainConfig, progress: bool = True, observation_transform=None) -> dict:
    """Train `cfg` into its run folder (resuming where `cfg.resume` says); the summary
    that `eval.json` holds. `observation_transform`: see `ppo.trainer.make_train`."""
    return run_seeds([cfg], progress, observation_transform)[0]


def init_seeds(trainer, keys):
    """The seeds' initial runners, each made alone and stacked on a leading seed axis.
    Not `vmap(init)`: batched over seeds, the orthogonal initialisers' QR factorisations
    run as LAPACK calls that split their batch over XLA's CPU thread pool, and two of
    them at once can each wait for pool threads the other holds (seen as a hang at the
    first chunk on 2 cores)."""
    return jax.tree.map(lambda *leaves: jax.numpy.stack(leaves), *(trainer.init(k) for k in keys))


def pretrained_body(trainer, cfg: C.TrainConfig):
    """The body parameters in `cfg.init_encoder`, checked against the run's shapes
    (traced, not compiled)."""
    from ceril_jax.ppo.trainer import runner_template, split_params

    shapes = split_params(runner_template(trainer.setup).params)[1]
    return encoder_file.load_matching(cfg.init_encoder, cfg.env, cfg.model, shapes)


def with_body(runner, body):
    """`runner` with its body parameters replaced by `body`, on each seed where the
    runner stacks several (`seeds=`); the optimiser states need no change (Adam's
    moments and count start at zero whatever the parameters)."""
    from ceril_jax.ppo.trainer import join_params, split_params

    heads, old = split_params(runner.params)
    new = jax.tree.map(lambda o, b: jax.device_put(np.broadcast_to(b, o.shape), o.sharding), old, body)
    return runner.replace(params=join_params(heads, new))


def program(trainer, seeds: list[int]):
    """(train_chunk, evaluate, the fresh runner) of the program that trains `seeds`: one
    run, or the seeds vmapped together (`seeds=`), jitted as a run is."""
    keys = [jax.random.PRNGKey(s) for s in seeds]
    if len(seeds) > 1:
        train_chunk, evaluate = (jax.jit(jax.vmap(f)) for f in (trainer.train_chunk, trainer.evaluate))
        return train_chunk, evaluate, init_seeds(trainer, keys)
    return jax.jit(trainer.train_chunk), trainer.evaluate, trainer.init(keys[0])


def run_seeds(
    cfgs: list[C.TrainConfig], progress: bool = True, observation_transform=None, traced_from_disk: bool = False
) -> list[dict]:
    """Train runs that differ only in `seed` and `out` in one program, `jax.vmap`ped over
    the seeds (as PureJaxRL trains seeds), each into its own folder as `run` writes one;
    their summaries. Each seed stops at its own `total_steps` (its env steps are its
    own). A seed's numbers are those of its run alone up to float reassociation. Several
    seeds start fresh; one may resume. `traced_from_disk` (the CLI's): the programs'
    traces kept in the compilation cache's folder are read back where they match the
    config and the package's files (`compile_cache.compile_program`); a Python caller
    traces its own, since its process may have changed the code the files hold."""
    if len(cfgs) > 1:
        check_group(cfgs)
    for c in cfgs:
        if not c.resume:
            check_fresh(Path(c.out))  # before anything is written or compiled
    # Several processes: each checks the folder, then process 0 alone writes the files
    # (orbax coordinates the checkpoints itself).
    if jax.process_count() > 1:
        from jax.experimental import multihost_utils

        multihost_utils.sync_global_devices(f"ceril_jax: {cfgs[0].out} checked")
    program = _Program(cfgs, observation_transform, traced_from_disk)
    stop = {"signal": None}

    def on_signal(signum, _frame):
        stop["signal"] = signum

    old_handlers = {s: signal.signal(s, on_signal) for s in (signal.SIGINT, signal.SIGTERM)}
    try:
        program.train(progress, stop)
    finally:
        for s, h in old_handlers.items():
            signal.signal(s, h)
    return program.summaries()


class _Program:
    """The one compiled program of `run_seeds`: its trainer, its runs' `_Record`s and
    runner (a leading seed axis when several seeds are vmapped)."""

    def __init__(self, cfgs: list[C.TrainConfig], observation_transform=None, traced_from_disk: bool = False):
        from ceril_jax.evaluate import make_film
        from ceril_jax.ppo.trainer import make_train

        self.cfg = cfg = cfgs[0]
        self.vmapped = len(cfgs) > 1
        trainer = self.trainer = make_train(cfg, observation_transform)
        self.observation_transform, self.traced_from_disk = observation_transform, traced_from_disk
        encoder = pretrained_body(trainer, cfg) if cfg.init_encoder else None  # checked before anything is written
        host = trainer.env.base if trainer.env.host_backed else None  # its state saved beside checkpoints
        primary = jax.process_index() == 0
        self.records = [RunRecord(c, primary, host) for c in cfgs]
        for record in self.records:
            record.open()
        self.train_chunk, self.evaluate, fresh = program(trainer, [c.seed for c in cfgs])
        if encoder is not None:
            fresh = with_body(fresh, encoder)
        if self.vmapped:
            self.runner = fresh
        else:

            def fresh_episodes(restored):
                """`restored` with new episodes: env states, carries and episode statistics
                of a reset with the key folded with the update count."""
                new = trainer.init(jax.random.fold_in(jax.random.PRNGKey(cfg.seed), int(restored.update)))
                return restored.replace(env_state=new.env_state, carry=new.carry, reset=new.reset, stats=new.stats)

            self.runner = self.records[0].restore(fresh, fresh_episodes)
        self.devices = {
            "backend": jax.default_backend(),
            "devices": [str(d) for d in mesh_devices(cfg.devices)],
            "processes": jax.process_count(),
        }
        if self.vmapped:
            self.devices["program_seeds"] = [c.seed for c in cfgs]
        print(f"training on {self.devices['backend']}: {', '.join(self.devices['devices'])}", file=sys.stderr)
        filmed = cfg.tb_video_decisions and not trainer.env.host_backed
        self.film = make_film(trainer.setup, cfg.tb_video_decisions) if filmed else None
        # Evaluations at `eval_points` evenly spaced points of the budget (sub-steps), the
        # last at its end: each chunk stops at the next point, so every run evaluates at the
        # same fractions of its budget, and a resumed run where an uninterrupted one does.
        self.budget = trainer.setup.budget  # sub-steps

    def pick(self, tree, i: int):
        """Run `i`'s part of a tree of the program (the whole tree for one run)."""
        return jax.tree.map(lambda x: x[i], tree) if self.vmapped else tree

    def eval_keys(self):
        folded = [jax.random.fold_in(r.eval_key, r.update) for r in self.records]
        return jax.numpy.stack(folded) if self.vmapped else folded[0]

    def reached(self, record) -> int:
        return C.evaluation_points_reached(record.substeps, self.budget, self.cfg.eval_points)

    def untils(self):
        ends = [C.next_evaluation_point(r.substeps, self.budget, self.cfg.eval_points) for r in self.records]
        return np.asarray(ends if self.vmapped else ends[0], np.int32)

    def compile(self) -> None:
        """Compiled here, outside the run's error handling: a tracing or shape error is
        a programming error and keeps its traceback. Says how long it took, whether the
        programs came from the compilation cache and their traces from disk
        (`compile_cache.compile_program`), and when the first update starts
        (`start_s` in eval.json: seconds from the command's start)."""
        runner, counts, key = self.runner, compile_cache.COUNTS, self.trace_key()
        t0, hits, misses = time.perf_counter(), counts.hits, counts.misses
        self.train_chunk, chunk_read = compile_cache.compile_program(
            self.train_chunk, (runner, self.untils()), key and f"train_chunk {key}"
        )
        self.evaluate, evaluate_read = compile_cache.compile_program(
            self.evaluate, (runner.policy_params, self.eval_keys()), key and f"evaluate {key}"
        )
        looked_up = counts.hits - hits + counts.misses - misses
        if looked_up:
            cached = f"{counts.hits - hits} of {looked_up} from the cache"
        elif self.trainer.env.host_backed:
            cached = "none cacheable: host callbacks"
        else:  # from Python, where JAX's persistent cache is not set up
            cached = "no compilation cache"
        if key is not None:
            cached += f", {chunk_read + evaluate_read} of 2 traced programs from disk"
        self.devices["start_s"] = round(seconds_since_start(), 2)
        self.devices["cached_programs"] = [counts.hits - hits, looked_up]  # [from the cache, looked up]
        self.devices["traced_programs_read"] = chunk_read + evaluate_read  # of 2, from the cache's traced/
        print(
            f"compiled in {time.perf_counter() - t0:.1f} s ({cached if self.cfg.cache else 'cache=false'}); "
            f"first update at {self.devices['start_s']:.1f} s from the command's start",
            file=sys.stderr,
        )

    def trace_key(self) -> str | None:
        """What the two programs' traces read besides their arguments (the config, less
        the folders it names, and the seeds), for `compile_cache.compile_program`; None
        where a traced program is not kept: a caller from Python (`run_seeds`), `cache=false`,
        host callbacks (jax.export cannot serialize them), an observation transform (code of
        no digest), a teacher (its parameters are constants of the trace), several processes
        or devices."""
        cfg, trainer = self.cfg, self.trainer
        if (
            not (self.traced_from_disk and cfg.cache)
            or trainer.env.host_backed
            or trainer.eval_env.host_backed
            or self.observation_transform is not None
            or cfg.teacher
            or jax.process_count() > 1
            or len(mesh_devices(cfg.devices)) > 1
        ):
            return None
        settings = {k: v for k, v in C.to_dict(cfg).items() if k not in ("out", "resume", "cache_dir")}
        return json.dumps([settings, [r.cfg.seed for r in self.records]], sort_keys=True, default=str)

    def train(self, progress: bool, stop: dict) -> None:
        """Chunks until every run is done or stopped (a signal in `stop["signal"]`)."""
        from tqdm import tqdm

        records, cfg = self.records, self.cfg
        primary = jax.process_index() == 0
        bar = tqdm(
            total=cfg.total_steps,
            initial=int(min(r.env_steps for r in records)),
            unit="step",
            disable=not (progress and primary),
            dynamic_ncols=True,
        )
        t0 = time.perf_counter()
        # the command's seconds before the run's clock (metrics' wall_s) starts: imports,
        # envs and model set up; wall_s + setup_s is the time from the command's start
        self.devices["setup_s"] = round(seconds_since_start(), 2)
        for record in records:
            record.start(t0)
        self.compile()
        training = [i for i, r in enumerate(records) if r.training]
        try:
            # A run resumed from a checkpoint whose evaluation was not written makes it first.
            missing = [i for i, r in enumerate(records) if r.evaluation_missing(self.budget)]
            going = not missing or self._evaluate(training, missing)
            while going and training and self._chunk(training):
                self._show(bar, [records[i] for i in training])
                training = [i for i in training if records[i].training]
                if stop["signal"] is not None:
                    for i in training:
                        records[i].fail(
                            f"interrupted by signal {stop['signal']}: checkpoint saved at update {records[i].update}"
                        )
                    break
        except DiskFullError as e:
            for i in training:
                records[i].disk_full(e)
        finally:
            bar.close()

    def _guarded(self, training: list[int], compute):
        """`compute()`, or None where a host env raised (then the runs stop, saving)."""
        try:
            return compute()
        except jax.errors.JaxRuntimeError:
            envs = {id(e.base): e.base for e in (self.trainer.env, self.trainer.eval_env) if e.host_backed}
            faults = [env.fault for env in envs.values() if env.fault is not None]
            if not faults:  # not a host env's own error: a fault of the program
                raise
            for i in training:  # the host env raised: keep what was learnt
                self.records[i].stop_on_error(faults[0], self.pick(self.runner, i))
            return None

    def _chunk(self, training: list[int]) -> bool:
        """One chunk of updates, its logs and the evaluations it reaches (`training`
        loses the runs that stopped on non-finite values); whether to go on."""
        records = self.records
        t_chunk = time.perf_counter()
        before = [self.reached(r) for r in records]

        def chunk():
            new_runner, metrics = self.train_chunk(self.runner, self.untils())
            return new_runner, jax.device_get(metrics)

        result = self._guarded(training, chunk)
        if result is None:
            return False
        new_runner, metrics = result
        elapsed = time.perf_counter() - t_chunk
        for i in list(training):
            record, mine = records[i], self.pick(metrics, i)
            fault = nonfinite(mine, self.pick(new_runner.learnt, i))
            if fault is None:
                record.log_chunk(mine, elapsed)
                continue
            bad, what = fault
            kept = (
                f"the last finite checkpoint (update {record.saved}) is kept"
                if record.saved is not None
                else "no checkpoint had been written"
            )
            record.fail(f"stopped: non-finite values at update {record.update + bad + 1} ({what}); {kept}")
            training.remove(i)
        if not training:  # every run stopped on non-finite values
            return False
        self.runner = new_runner
        for i in training:  # the checkpoint before the evaluation's writes (a resume makes a missing one)
            records[i].save(self.pick(new_runner, i))
        due = [i for i in training if self.reached(records[i]) > before[i] or not records[i].training]
        return not due or self._evaluate(training, due)

    def _evaluate(self, training: list[int], due: list[int]) -> bool:
        """The evaluations of the runs `due`; whether to go on."""
        from ceril_jax.evaluate import film_episode, still

        runner, cfg = self.runner, self.cfg
        returns = self._guarded(training, lambda: np.asarray(self.evaluate(runner.policy_params, self.eval_keys())))
        if returns is None:
            return False
        for i in due:
            record = self.records[i]
            record.log_evaluation(self.pick(returns, i), self.pick(runner, i))
            if self.film is not None:
                key = jax.random.fold_in(record.eval_key, record.update)
                filmed = film_episode(self.trainer.setup, self.pick(runner.policy_params, i), key, film=self.film)
                picture = still(self.trainer.setup, filmed, viz.scale_for((cfg.sim.height, cfg.sim.width), 160))
                record.writer.add_image("eval_video", picture, int(record.env_steps), dataformats="HWC")
        return True

    def _show(self, bar, shown: list[RunRecord]) -> None:
        """The progress bar: the slowest run's env steps, recent returns, speed, evaluation."""
        bar.update(int(min(r.env_steps for r in shown)) - bar.n)
        chunk = self.cfg.updates_per_chunk
        recent = [row["episode_return"] for r in shown for row in r.rows[-chunk:] if row["episodes"] > 0]
        evals = [r.evals[-1]["mean_return"] for r in shown if r.evals]
        bar.set_postfix(
            ret=f"{np.mean(recent):.1f}" if recent else "-",
            sps=f"{np.sum([r.rows[-1]['steps_per_s'] for r in shown]):.0f}",
            eval=f"{np.mean(evals):.1f}" if evals else "-",
        )

    def summaries(self) -> list[dict]:
        """Each run's eval.json (the final policy evaluated where no evaluation was made
        at its last update), printed."""
        summaries = []
        for i, record in enumerate(self.records):
            policy, key = self.pick(self.runner.policy_params, i), jax.random.fold_in(record.eval_key, record.update)
            final = lambda policy=policy, key=key: np.asarray(self.trainer.evaluate(policy, key))  # noqa: E731
            summaries.append(record.summary(final, self.devices))
            record.writer.close()
            print(json.dumps(summaries[-1]))
        return summaries


def check_group(cfgs: list[C.TrainConfig]) -> None:
    """Named errors, before anything compiles, for seeds that cannot share one program."""
    same = lambda c: {k: v for k, v in C.to_dict(c).items() if k not in ("seed", "out")}  # noqa: E731
    for c in cfgs[1:]:
        if same(c) != same(cfgs[0]):
            raise ValueError("seeds= trains runs that differ only in seed and out in one program; these differ further")
    seeds = [c.seed for c in cfgs]
    if len(set(seeds)) != len(seeds) or len({c.out for c in cfgs}) != len(cfgs):
        raise ValueError(f"seeds={','.join(map(str, seeds))} is invalid: each seed once, each into its own folder")
    cfg = cfgs[0]
    if any(c.resume for c in cfgs):
        raise ValueError("seeds= starts fresh runs: resume each seed's folder on its own (resume=DIR/seed<S>)")
    if sim.is_bridged(cfg.env):
        raise ValueError(
            f"seeds= with env={cfg.env!r}: a host-bridged env steps one set of host envs; train its seeds one by one"
        )
    if len(mesh_devices(cfg.devices)) > 1:
        raise ValueError("seeds= trains on one device: give devices=1 (the seeds share it)")


def start_processes(cfg: C.TrainConfig) -> None:
    """Join the other processes of a multi-process run (`distributed.*`, or the cluster's
    variables with coordinator=auto, or JAX_COORDINATOR_ADDRESS), before JAX starts."""
    d = cfg.distributed
    address = d.coordinator or os.environ.get("JAX_COORDINATOR_ADDRESS", "")
    if not address:
        return
    if not cfg.out:
        raise ValueError("out= is required with several processes: every process must write to the same run folder")
    jax.config.update("jax_cpu_collectives_implementation", "gloo")  # CPU processes talk through gloo
    if address == "auto":
        jax.distributed.initialize()
    else:
        jax.distributed.initialize(address, d.num_processes or None, d.process_id if d.process_id >= 0 else None)


def check_devices(cfg: C.TrainConfig) -> None:
    """The device count against this machine and the env batch, before anything compiles."""
    check(cfg.devices, cfg.ppo.num_envs)


def usage() -> str:
    return cli.help_text(__doc__, C.keys(), "keys (key=value; `preset=best` sets some per env, see docs/CONFIG.md):")


def main(argv: list[str]) -> int:
    if any(a in ("-h", "--help") for a in argv):
        print(usage())
        return 0
    progress = sys.stderr.isatty() or os.environ.get("CERIL_PROGRESS") == "1"
    try:  # bad options, found before anything compiles
        cfgs = seed_configs(argv)
        if cfgs:
            check_devices(cfgs[0])
            check_group(cfgs)
        else:
            cfgs = [load_config(argv)]
            start_processes(cfgs[0])
            check_devices(cfgs[0])
        if cfgs[0].cache:  # before anything compiles: JAX reads the setting once
            compile_cache.enable(cfgs[0].cache_dir)
    except ValueError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    except OSError as e:  # the cache's folder cannot be made
        print(f"error: cache_dir={cfgs[0].cache_dir!r} is invalid: {e}", file=sys.stderr)
        return 2
    print(f"run folder{'s' if len(cfgs) > 1 else ''}: {', '.join(c.out for c in cfgs)}", file=sys.stderr)
    try:
        summaries = run_seeds(cfgs, progress=progress, traced_from_disk=True)
    # A folder or encoder file that cannot be used as asked; anything else keeps its traceback.
    except (RunFolderError, encoder_file.EncoderFileError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    return 0 if all(s["status"].startswith(("finished", "interrupted")) for s in summaries) else 1


def seed_configs(argv: list[str]) -> list[C.TrainConfig] | None:
    """For `seeds=S1,S2,...`: one config per seed, into `out/seed<S>` (`out` numbered
    under runs/ when not given); None without `seeds`."""
    if not any(a.startswith("seeds=") for a in argv):  # the cheap case: no second parse
        return None
    base = C.parse(argv)
    if not base.seeds:
        return None
    from ceril_jax.ppo.trainer import check_run_options

    check_run_options(base)  # as for one run
    if any(a.startswith("seed=") for a in argv) or base.resume:
        raise ValueError("seed= cannot be given with seeds=, nor resume= (resume each seed's folder on its own)")
    if _coordinated(base):
        raise ValueError("seeds= trains in one process: give no distributed.coordinator")
    parent = Path(base.out) if base.out else numbered_folder(Path("runs"), f"{base.env}_{base.model}")
    return [dataclasses.replace(base, seed=s, seeds=(), out=str(parent / f"seed{s}")) for s in base.seeds]


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
