"""One command-line grammar (ceril_jax.cli): every entry point answers `--help` with its
keys and a bad key with one named error line and exit status 2."""

import importlib
import os
import subprocess
import sys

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


def _keys(name: str) -> list[str]:
    module = importlib.import_module(name)
    return [k for k, _, _ in (C.keys() if name == "ceril_jax.train" else cli.keys(module.Options))]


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
