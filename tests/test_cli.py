"""One command-line grammar (ceril_jax.cli): every entry point answers `--help` with its
keys and a bad key with one named error line and exit status 2."""

import importlib
import os
import subprocess
import sys
from pathlib import Path

import pytest

from ceril_jax import cli
from ceril_jax import config as C

# Each entry point and a key it must list, written out here (not read from the code).
KNOWN_KEY = {
    "ceril_jax.train": "ppo.gae_lambda",
    "ceril_jax.evaluate": "checkpoint",
    "ceril_jax.table": "vmap_seeds",
    "ceril_jax.demo": "accumulate",
    "ceril_jax.events.show": "threshold",
}
ENTRY_POINTS = tuple(KNOWN_KEY)
# Each benchmark script and a key it must list.
BENCHMARK_KEY = {
    "brax_ppo": "timesteps",
    "bridge_throughput": "num_envs",
    "control_throughput": "baseline",
    "event_throughput": "capacity",
    "gym_export": "sb3_updates",
    "nets_throughput": "minibatches",
    "pong_throughput": "rounds",
    "profile_update": "top",
    "reactivity": "policies",
    "scaling": "devices",
    "seeds_throughput": "seeds",
    "sim_throughput": "gym_seconds",
    "time_to_solve": "sb3_seeds",
    "train_throughput": "dense",
    "update_breakdown": "repeats",
}
# Each experiment script and a key it must list.
EXPERIMENT_KEY = {
    "encoder_offline": "minibatch",
    "ladder": "envs",
    "mountaincar_optimum": "grid",
    "noisy_state": "scale",
    "pretrain_encoder": "steps",
    "projection_error": "checkpoint",
}
ROOT = Path(__file__).resolve().parent.parent
SCRIPTS = {
    **{("benchmarks", k): v for k, v in BENCHMARK_KEY.items()},
    **{("experiments", k): v for k, v in EXPERIMENT_KEY.items()},
}


def _keys(name: str) -> list[str]:
    """The entry point's keys, walked from its options dataclass here (not by the code
    that writes the help): each field, a nested dataclass's as `section.field`."""
    import dataclasses

    def walk(cls, prefix=""):
        for f in dataclasses.fields(cls):
            kind = cls.__annotations__.get(f.name) if isinstance(f.type, str) else f.type
            nested = f.default_factory if f.default_factory is not dataclasses.MISSING else None
            if nested is not None and dataclasses.is_dataclass(nested):
                yield from walk(nested, f"{prefix}{f.name}.")
            elif not (isinstance(kind, type) and dataclasses.is_dataclass(kind)):
                yield prefix + f.name

    module = importlib.import_module(name)
    return list(walk(C.TrainConfig if name == "ceril_jax.train" else module.Options))


@pytest.mark.parametrize("name", ENTRY_POINTS)
def test_help_lists_the_keys_and_a_bad_key_is_named(name, capsys):
    module = importlib.import_module(name)
    assert module.main(["--help"]) == 0
    printed = capsys.readouterr().out
    keys = _keys(name)
    assert KNOWN_KEY[name] in keys and all(f"\n  {key}=" in printed for key in keys)
    assert module.main(["no_such_key=1"]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("error: ") and "no_such_key" in err and len(err.splitlines()) == 1


def test_exit_status_through_python_m():
    env = {**os.environ, "JAX_PLATFORMS": "cpu"}
    procs = {
        name: subprocess.Popen(
            [sys.executable, "-m", name, "no_such_key=1"], stdout=subprocess.PIPE, stderr=subprocess.PIPE, env=env
        )
        for name in ENTRY_POINTS
    }
    for name, proc in procs.items():
        _, err = proc.communicate(timeout=120)
        assert proc.returncode == 2, (name, err)
        assert b"no_such_key" in err


def test_options_are_typed_and_checked():
    from ceril_jax import evaluate

    options = cli.parse(evaluate.Options, ["out=runs/x", "episodes=3", "deterministic=false"])
    assert (options.out, options.episodes, options.deterministic) == ("runs/x", 3, False)
    for bad, named in (["out=runs/x", "episodes=three"], "episodes"), (["out=runs/x", "fps=0"], "fps"), (["x"], "x"):
        with pytest.raises(ValueError, match=named):
            cli.parse(evaluate.Options, bad)
    with pytest.raises(ValueError, match="out="):
        cli.parse(evaluate.Options, [])


def test_every_script_is_listed():
    for folder in ("benchmarks", "experiments"):
        assert sorted(p.stem for p in (ROOT / folder).glob("*.py")) == sorted(k for f, k in SCRIPTS if f == folder)


@pytest.mark.parametrize("folder, name", sorted(SCRIPTS))
def test_scripts_take_the_same_grammar(folder, name, capsys, monkeypatch):
    monkeypatch.syspath_prepend(str(ROOT / folder))  # their sibling imports, as when run as scripts
    module = importlib.import_module(name)
    assert module.main(["--help"]) == 0
    printed = capsys.readouterr().out
    assert f"\n  {SCRIPTS[folder, name]}=" in printed
    assert module.main(["no_such_key=1"]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("error: ") and "no_such_key" in err and len(err.splitlines()) == 1


def test_a_trainer_benchmark_passes_trainer_keys_to_every_model():
    from ceril_jax.timing import TrainerOptions

    options = cli.parse(TrainerOptions, ["models=state,ceril", "ppo.lr=0.5", "env=pendulum"], rest="overrides")
    assert options.models == ("state", "ceril") and options.overrides == ("ppo.lr=0.5",)
    configs = options.configs("updates_per_chunk=3")
    assert list(configs) == ["state", "ceril"]
    assert all(c.env == "pendulum" and c.ppo.lr == 0.5 and c.updates_per_chunk == 3 for c in configs.values())
    with pytest.raises(ValueError, match=r"ppo.lr=-1.0 is invalid"):  # checked when parsed
        cli.parse(TrainerOptions, ["models=state", "ppo.lr=-1"], rest="overrides")
    with pytest.raises(ValueError, match="models"):
        cli.parse(TrainerOptions, ["models=nope"], rest="overrides")


def test_a_list_option_takes_commas_brackets_a_single_value_or_null():
    import dataclasses

    @dataclasses.dataclass(frozen=True)
    class Lists:
        sizes: tuple[int, ...] = (1,)
        maybe: tuple[int, ...] | None = None

    assert cli.parse(Lists, ["sizes=2,3", "maybe=4"]) == Lists((2, 3), (4,))
    assert cli.parse(Lists, ["sizes=[5]", "maybe=null"]) == Lists((5,), None)
    with pytest.raises(ValueError, match="sizes"):
        cli.parse(Lists, ["sizes=a,b"])
