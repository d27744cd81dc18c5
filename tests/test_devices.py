"""Data parallel over devices: 1, 2 and 4 forced host devices train the same numbers (ceril: 1 and 4)."""

import json
import os
import subprocess
import sys

import numpy as np
import pytest

pytestmark = pytest.mark.slow  # trains in a subprocess with 4 forced CPU devices

TINY = [
    "env=cartpole",
    "sim.height=36",
    "sim.width=36",
    "sim.substeps=2",
    "ppo.num_envs=8",
    "ppo.num_steps=8",
    "ppo.minibatch_size=16",
    "ppo.epochs=2",
    "updates_per_chunk=2",
    "net.channels=[4,8,8]",
    "net.features=16",
    "net.hidden=[16,16]",
    "net.sparse_blocks=0",  # the dense first layer: the same sums (tests/test_nets.py), a shorter compile
    "tb_video_decisions=0",
]

# The models and device counts (ceril's compile is the long part; host-bridged envs over
# several devices: tests/test_distributed.py, one device per process).
RUNS = (("state", (1, 2, 4)), ("ceril", (1, 4)))

# Trains each model for one chunk on 1, 2 and 4 devices (the trainer's own programs, as
# the CLI runs them) and saves the parameters, and on how many devices the env batch lay.
SCRIPT = """
import json, sys
from pathlib import Path
import jax, numpy as np
from ceril_jax import config as C
from ceril_jax.ppo.trainer import make_train
from ceril_jax.train import main

out, tiny, RUNS = Path(sys.argv[1]), json.loads(sys.argv[2]), json.loads(sys.argv[3])
assert jax.device_count() == 4
bad = main(tiny + ["model=state", "devices=4", "ppo.num_envs=6", f"out={out / 'bad'}"])
report = {"bad": bad, "bad_folder": (out / "bad").exists()}
for model, counts in RUNS:
    for n in counts:
        trainer = make_train(C.parse(tiny + [f"model={model}", f"devices={n}"]))
        runner, metrics = trainer.train_chunk(trainer.init(jax.random.PRNGKey(0)))
        leaves = {str(i): np.asarray(x) for i, x in enumerate(jax.tree.leaves(runner.params))}
        np.savez(out / f"{model}{n}.npz", **leaves)
        report[f"{model}{n}"] = {
            "env_devices": len(runner.env_state.reward.sharding.device_set),
            "param_devices": len(jax.tree.leaves(runner.params)[0].sharding.device_set),
            "return": float(np.asarray(metrics["episode_return"]).sum()),
        }
print("REPORT " + json.dumps(report))
"""


def test_same_parameters_on_1_2_and_4_devices(tmp_path):
    """One subprocess (one compile per model and device count; xdist workers would each
    start their own if this were split over several tests)."""
    flags = f"{os.environ.get('XLA_FLAGS', '')} --xla_force_host_platform_device_count=4".strip()
    env = {**os.environ, "XLA_FLAGS": flags, "JAX_PLATFORMS": "cpu"}
    done = subprocess.run(
        [sys.executable, "-c", SCRIPT, str(tmp_path), json.dumps(TINY), json.dumps(RUNS)],
        env=env,
        capture_output=True,
        text=True,
        timeout=600,
    )
    assert done.returncode == 0, done.stderr[-3000:]
    report = json.loads(done.stdout.split("REPORT ", 1)[1])
    # an env batch that does not divide over the devices: a named error, before any folder
    assert report["bad"] == 2 and not report["bad_folder"]
    assert "ppo.num_envs=6" in done.stderr and "divide by 4" in done.stderr
    for model, counts in RUNS:
        # the env batch split over the devices, the parameters on every one of them
        assert [report[f"{model}{n}"]["env_devices"] for n in counts] == list(counts)
        assert [report[f"{model}{n}"]["param_devices"] for n in counts] == list(counts)
        one = np.load(tmp_path / f"{model}1.npz")
        for n in counts[1:]:
            many = np.load(tmp_path / f"{model}{n}.npz")
            assert sorted(many.files) == sorted(one.files)
            for name in one.files:
                # the same global batch and random streams; only float32 sums are reassociated
                np.testing.assert_allclose(many[name], one[name], rtol=1e-4, atol=1e-5, err_msg=f"{model} {n} devices")
            assert report[f"{model}{n}"]["return"] == pytest.approx(report[f"{model}1"]["return"], rel=1e-5)
