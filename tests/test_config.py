"""The key table: generated from the config dataclasses, equal to the README's, and
every key in it is one the command line takes, with the default it shows."""

import re
from pathlib import Path

import pytest

from ceril_jax import config as C
from ceril_jax.train import main

README = Path(__file__).resolve().parent.parent / "README.md"


def test_readme_key_table_is_the_generated_one():
    text = README.read_text()
    block = re.search(r"<!-- keys:[^\n]*-->\n(.*?)<!-- /keys -->", text, re.S)
    assert block, "README has no generated key table"
    assert block.group(1) == C.key_table(), "README's key table is stale: paste `python -m ceril_jax.config`"


def test_every_key_is_documented():
    undocumented = [name for name, _, doc in C.keys() if not doc]
    assert not undocumented


@pytest.mark.parametrize("name,default", [(n, d) for n, d, _ in C.keys() if n not in ("preset", "resume")])
def test_each_key_is_taken_by_the_command_line_with_its_default(name, default):
    # preset=paper on CartPole: the authors' CartPole row, which the PPO defaults are
    cfg = C.parse(["env=cartpole", "preset=paper", f"{name}={C.show_value(default)}"])
    value = C.to_dict(cfg)
    for part in name.split("."):
        value = value[part]
    assert (tuple(value) if isinstance(value, list) else value) == default


def test_help_lists_every_key(capsys):
    assert main(["--help"]) == 0
    printed = capsys.readouterr().out
    assert all(f"  {name}=" in printed for name, _, _ in C.keys())


def test_model_registry_options_are_config_fields():
    """Each model's net.* options exist in ModelConfig, and each ModelConfig field is read
    by some model or by the agent (heads, detach), so none is set in vain."""
    import dataclasses

    from ceril_jax.nets.registry import MODELS

    fields = {f.name for f in dataclasses.fields(C.ModelConfig)}
    used = {option for info in MODELS.values() for option in info.options}
    assert used <= fields
    agent_fields = {"hidden", "detach_encoder", "head_input", "head_stack"}
    assert fields - used == agent_fields
    assert C.MODELS == tuple(MODELS)


def test_config_files_written_with_the_old_net_name_still_load():
    """Run folders written when `net` was saved as `model_cfg` resume and evaluate as they were."""
    cfg = C.parse(["env=pendulum", "net.features=96", "ppo.lr=1e-4"])
    saved = {("model_cfg" if k == "net" else k): v for k, v in C.to_dict(cfg).items()}
    assert "net" not in saved
    assert C.from_dict(saved) == cfg


def test_list_options_take_comma_separated_values():
    """`net.hidden=256,256` as `seeds=0,1,2` is written; the bracket form means the same."""
    commas = C.parse(["env=mountaincar", "net.hidden=256,256", "sim.crop=0.1,0.9,0.2,0.8"])
    brackets = C.parse(["env=mountaincar", "net.hidden=[256,256]", "sim.crop=[0.1,0.9,0.2,0.8]"])
    assert commas.net.hidden == brackets.net.hidden == (256, 256)
    assert commas.sim.crop == brackets.sim.crop == (0.1, 0.9, 0.2, 0.8)
    with pytest.raises(ValueError, match="net.features"):
        C.parse(["env=mountaincar", "net.features=128,64"])  # not a list option: still refused


def test_benchmark_options_check_every_override_before_anything_is_timed(capsys):
    from ceril_jax.timing import trainer_configs, trainer_parser

    parser = trainer_parser("a trainer benchmark", ["ceril"])
    configs = trainer_configs(
        parser, parser.parse_args(["ppo.lr=0.5", "--models", "state", "ceril"]), "updates_per_chunk=3"
    )
    assert list(configs) == ["state", "ceril"]
    assert all(c.ppo.lr == 0.5 and c.updates_per_chunk == 3 for c in configs.values())
    with pytest.raises(SystemExit):  # a bad value: the parser's error, naming the key
        trainer_configs(parser, parser.parse_args(["ppo.lr=-1", "--models", "state"]))
    assert "ppo.lr=-1.0 is invalid" in capsys.readouterr().err
    with pytest.raises(SystemExit):  # an override after --models is not taken for a model
        parser.parse_args(["--models", "ceril", "ppo.lr=1"])
    assert "invalid choice: 'ppo.lr=1'" in capsys.readouterr().err
