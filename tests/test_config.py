"""The key table: generated from the config dataclasses, equal to docs/CONFIG.md's, and
every key in it is one the command line takes, with the default it shows."""

import re
from pathlib import Path

import pytest

from ceril_jax import config as C

ROOT = Path(__file__).resolve().parent.parent
CONFIG_DOC = ROOT / "docs" / "CONFIG.md"


def test_the_documented_key_table_is_the_generated_one():
    text = CONFIG_DOC.read_text()
    block = re.search(r"<!-- keys:[^\n]*-->\n(.*?)<!-- /keys -->", text, re.S)
    assert block, "docs/CONFIG.md has no generated key table"
    assert block.group(1) == C.key_table(), "docs/CONFIG.md's key table is stale: paste `python -m ceril_jax.config`"


def test_every_key_is_documented():
    undocumented = [name for name, _, doc in C.keys() if not doc]
    assert not undocumented


# A value other than the default for every key (with the keys it needs beside it): an
# override the parser ignored would leave the default and fail.
OTHER_VALUES = {
    "env": ("pendulum", []),
    "model": ("state", []),
    "seed": (7, []),
    "seeds": ((3, 4), []),
    "total_steps": (12345, []),
    "out": ("runs/elsewhere", []),
    "updates_per_chunk": (3, []),
    "eval_points": (5, []),
    "eval_episodes": (7, []),
    "eval_deterministic": (False, []),
    "tb_video_decisions": (9, []),
    "init_encoder": ("runs/pretrained.encoder", []),
    "teacher": ("runs/cartpole_state_1", []),
    "devices": (1, []),
    "cache": (False, []),
    "cache_dir": ("/tmp/elsewhere", []),
    "sim.substeps": (4, []),
    "sim.height": (48, []),
    "sim.width": (56, []),
    "sim.crop": ((0.2, 0.8, 0.1, 0.9), []),
    "sim.physics_index": ((49, 54), ["env=pong"]),
    "sim.disturbance.rate": (2.0, ["sim.disturbance.magnitude=0.1"]),
    "sim.disturbance.magnitude": (0.3, ["sim.disturbance.rate=1"]),
    "sim.disturbance.target": ("cart", ["sim.disturbance.rate=1", "sim.disturbance.magnitude=0.1"]),
    "events.threshold_pos": (0.3, []),
    "events.threshold_neg": (0.25, []),
    "events.refractory": (0.001, []),
    "events.mismatch_sigma": (0.05, []),
    "events.threshold_noise": (0.01, []),
    "events.shot_noise_rate": (0.5, []),
    "events.leak_rate": (0.1, []),
    "control.mode": ("random", []),
    "control.min_substeps": (2, []),
    "control.max_substeps": (2, []),
    "control.min_events": (20, []),
    "net.channels": ((8, 16, 16), []),
    "net.kernels": ((4, 4, 3), []),
    "net.strides": ((2, 2, 1), []),
    "net.features": (96, []),
    "net.hidden": ((32, 32), []),
    "net.decay_init": ((-2.0, 2.0), []),
    "net.padding": ("same", []),
    "net.integrate": (0.5, []),
    "net.sparse_blocks": (8, []),
    "net.detach_encoder": (False, []),
    "net.head_input": ("both", ["net.head_stack=1"]),
    "net.head_stack": (3, ["net.head_input=projection"]),
    "net.critic_input": ("state", ["model=naturecnn"]),
    "ppo.num_envs": (16, []),
    "ppo.num_steps": (64, []),
    "ppo.lr": (0.0005, []),
    "ppo.encoder_lr": (0.002, []),
    "ppo.anneal_lr": (True, ["model=naturecnn"]),
    "ppo.gamma": (0.95, []),
    "ppo.gae_lambda": (0.9, []),
    "ppo.epochs": (3, []),
    "ppo.proj_epochs": (2, []),
    "ppo.proj_fraction": (0.5, []),
    "ppo.proj_minibatch_size": (128, []),
    "ppo.warmup_updates": (2, []),
    "ppo.heads_gate": (0.3, []),
    "ppo.proj_sequence": (2, []),
    "ppo.minibatch_size": (128, []),
    "ppo.clip": (0.1, []),
    "ppo.ent_coef": (0.01, []),
    "ppo.vf_coef": (0.25, []),
    "ppo.proj_coef": (2.0, []),
    "ppo.teacher_coef": (2.0, []),
    "ppo.proj_normalize": (True, ["model=naturecnn"]),
    "ppo.normalize_obs": (True, ["model=state"]),
    "ppo.normalize_targets": (True, []),
    "ppo.normalize_reward": (True, []),
    "ppo.max_grad_norm": (1.0, []),
    "ppo.value_loss": ("l1", []),
    "ppo.normalize_advantages": (False, []),
    "ppo.time_weighting": (True, []),
    "distributed.coordinator": ("localhost:12355", ["distributed.num_processes=2", "distributed.process_id=0"]),
    "distributed.num_processes": (2, ["distributed.coordinator=localhost:12355", "distributed.process_id=0"]),
    "distributed.process_id": (1, ["distributed.coordinator=localhost:12355", "distributed.num_processes=2"]),
}


def test_every_key_has_another_value_to_try():
    assert set(OTHER_VALUES) == {n for n, _, _ in C.keys()} - {"preset", "resume"}


@pytest.mark.parametrize("name", sorted(OTHER_VALUES))
def test_each_key_is_taken_by_the_command_line(name):
    """Each key set to a value other than its default (and other than its CartPole
    preset's) comes back from the parser as that value."""
    other, beside = OTHER_VALUES[name]

    def value(argv):
        v = C.to_dict(C.parse(["env=cartpole", *beside, *argv]))
        for part in name.split("."):
            v = v[part]
        return tuple(v) if isinstance(v, list) else v

    try:
        preset = value([])
    except ValueError:  # the key is required beside the others (distributed.*)
        preset = None
    assert other != {n: d for n, d, _ in C.keys()}[name] and other != preset
    assert value([f"{name}={C.show_value(other)}"]) == other


def test_one_list_of_keys_that_leave_a_runs_numbers_unchanged():
    """config.py's lists, which train.py (resumable keys) and table.py (uncompared keys)
    read: every name in them is a key, and they differ only where they should (the table
    ignores the folder, the seed list and the sparse layer's budget; a resume may change how the
    evaluation acts, which the table compares)."""
    names = {n for n, _, _ in C.keys()}
    assert set(C.RESUMABLE) <= names and set(C.NOT_COMPARED) <= names
    assert set(C.RESUMABLE) - set(C.NOT_COMPARED) == {"eval_deterministic"}
    assert set(C.NOT_COMPARED) - set(C.RESUMABLE) == {"out", "resume", "seeds", "net.sparse_blocks"}


def test_model_registry_options_are_config_fields():
    """Each model's net.* options exist in ModelConfig, and each ModelConfig field is read
    by some model or by the agent (heads, detach), so none is set in vain."""
    import dataclasses

    from ceril_jax.registry import MODELS

    fields = {f.name for f in dataclasses.fields(C.ModelConfig)}
    used = {option for info in MODELS.values() for option in info.options}
    assert used <= fields
    agent_fields = {"hidden", "detach_encoder", "head_input", "head_stack", "critic_input"}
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


@pytest.mark.parametrize(
    "args, named",
    [
        (["env=pong", "sim.disturbance.rate=1", "sim.disturbance.magnitude=1"], "sim.disturbance=Disturbance("),
        (["env=cartpole", "sim.physics_index=[2]"], "sim.physics_index=(2,) is invalid for env 'cartpole'"),
        (["env=cartpole", "sim.crop=[0.5,0.4,0,1]"], "sim.crop=(0.5, 0.4, 0.0, 1.0) is invalid"),
        (["sim.disturbance.rate=nan", "sim.disturbance.magnitude=1"], "sim.disturbance.rate=nan"),
        (["env=pendulum", "sim.disturbance.rate=1", "sim.disturbance.target=cart"], "sim.disturbance.target='cart'"),
        (["sim.disturbance.rate=-2", "sim.disturbance.magnitude=1"], "sim.disturbance.rate=-2.0"),
    ],
)
def test_bad_env_options_are_named_as_the_config_keys(args, named):
    from ceril_jax.ppo.trainer import env_options  # the checks that need the env (its targets)

    with pytest.raises(ValueError) as error:
        env_options(C.parse(args))
    assert named in str(error.value)
