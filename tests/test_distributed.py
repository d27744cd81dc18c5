"""Two processes on localhost (jax.distributed, CPU collectives through gloo) train one
run: both finish with the same parameters, equal to one process's at the same global
batch, and the run folder is written once."""

import hashlib
import json
import os
import socket
import subprocess
import sys

import numpy as np
import pytest

pytestmark = pytest.mark.slow  # three training processes

TINY = [
    "env=cartpole",
    "model=state",
    "ppo.num_envs=8",
    "ppo.num_steps=8",
    "ppo.minibatch_size=16",
    "ppo.epochs=2",
    "updates_per_chunk=2",
    "eval_points=1000",
    "eval_episodes=2",
    "total_steps=256",
    "net.hidden=[16,16]",
    "tb_video_decisions=0",
]

# One process of the run: trains through the CLI, then restores the checkpoint into the
# run's own sharded layout and reports a digest of its copy of the parameters.
PROCESS = """
import hashlib, json, sys
from pathlib import Path
import jax, numpy as np
from ceril_jax import config as C
from ceril_jax.ppo.trainer import make_train
from ceril_jax.run_folder import Checkpoints
from ceril_jax.train import main

code = main(sys.argv[1:])
cfg = C.parse(sys.argv[1:])
trainer = make_train(cfg)
ckpt = Checkpoints(Path(cfg.out), create=False)
step, runner = ckpt.restore_latest_good(ckpt.latest, trainer.init(jax.random.PRNGKey(cfg.seed)), set_aside=False)
local = b"".join(np.asarray(x.addressable_data(0)).tobytes() for x in jax.tree.leaves(runner.params))
# A host-bridged env: one chunk of the trainer's program; each process keeps the host
# envs of its own devices.
bridged = make_train(C.parse(sys.argv[1:] + ["env=gym:CartPole-v1"]))
trained, _ = bridged.train_chunk(bridged.init(jax.random.PRNGKey(0)))
leaves = [np.asarray(x.addressable_data(0)) for x in jax.tree.leaves(trained.params)]
np.savez(Path(f"{cfg.out}_bridged{jax.process_index()}.npz"), *leaves)
hosts = {str(i): len(h.envs) for i, h in bridged.env.base.hosts.items()}
print("REPORT " + json.dumps({"code": code, "process": jax.process_index(), "count": jax.process_count(),
      "step": step, "digest": hashlib.sha256(local).hexdigest(), "hosts": hosts}))
"""


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("localhost", 0))
        return s.getsockname()[1]


def report(done: subprocess.CompletedProcess) -> dict:
    assert done.returncode == 0, done.stderr[-3000:]
    return json.loads(done.stdout.split("REPORT ", 1)[1])


def params_of(folder):
    """The latest checkpoint's parameters, restored onto this process's one device."""
    import jax

    from ceril_jax import config as C
    from ceril_jax.ppo.trainer import make_train
    from ceril_jax.run_folder import Checkpoints

    trainer = make_train(C.parse(TINY))
    ckpt = Checkpoints(folder, create=False)
    step, runner = ckpt.restore_latest_good(ckpt.latest, trainer.init(jax.random.PRNGKey(0)), set_aside=False)
    return step, runner.params


def test_two_processes_train_one_run(tmp_path):
    # one device per process, compiled as this process compiles (conftest's flags)
    flags = [f for f in os.environ.get("XLA_FLAGS", "").split() if "device_count" not in f]
    env = {**os.environ, "JAX_PLATFORMS": "cpu", "XLA_FLAGS": " ".join(flags)}
    shared = tmp_path / "two"
    address = f"localhost:{free_port()}"
    processes = [
        subprocess.Popen(
            [sys.executable, "-c", PROCESS, *TINY, f"out={shared}", f"distributed.coordinator={address}"]
            + ["distributed.num_processes=2", f"distributed.process_id={i}"],
            env=env,
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
        )
        for i in range(2)
    ]
    one = subprocess.run(
        [sys.executable, "-c", PROCESS, *TINY, f"out={tmp_path / 'one'}"], env=env, capture_output=True, text=True
    )
    results = []
    for proc in processes:
        stdout, stderr = proc.communicate(timeout=600)
        results.append(report(subprocess.CompletedProcess(proc.args, proc.returncode, stdout, stderr)))
    single = report(one)
    assert [r["code"] for r in results] == [0, 0] and sorted(r["process"] for r in results) == [0, 1]
    assert all(r["count"] == 2 for r in results) and single["count"] == 1
    # both processes restore the same parameters from the one checkpoint
    assert results[0]["digest"] == results[1]["digest"] and results[0]["step"] == single["step"]
    summary = json.loads((shared / "eval.json").read_text())
    assert summary["processes"] == 2 and len(summary["devices"]) == 2
    # written once: one header in metrics.csv, one set of checkpoint steps
    metrics = (shared / "metrics.csv").read_text().splitlines()
    assert sum(line.startswith("update,") for line in metrics) == 1
    assert len(list((shared / "tb").glob("events.*"))) == 1
    steps = sorted(p.name for p in (shared / "checkpoints").iterdir())
    assert steps == sorted(p.name for p in (tmp_path / "one" / "checkpoints").iterdir())
    # equal to one process at the same global batch, up to float32 reassociation
    (step_two, two), (step_one, ref) = params_of(shared), params_of(tmp_path / "one")
    assert step_two == step_one
    import jax

    for a, b in zip(jax.tree.leaves(two), jax.tree.leaves(ref)):
        np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=1e-4, atol=1e-5)
    assert (
        hashlib.sha256(b"".join(np.asarray(x).tobytes() for x in jax.tree.leaves(ref))).hexdigest() == single["digest"]
    )
    # The bridged env: each process steps the 4 host envs of its one device, and trains
    # the parameters one process does with all 8.
    assert [r["hosts"] for r in sorted(results, key=lambda r: r["process"])] == [{"0": 4}, {"1": 4}]
    assert single["hosts"] == {"0": 8}
    one_b = np.load(f"{tmp_path / 'one'}_bridged0.npz")
    for process in (0, 1):
        two_b = np.load(f"{shared}_bridged{process}.npz")
        for name in one_b.files:
            np.testing.assert_allclose(two_b[name], one_b[name], rtol=1e-4, atol=1e-5)
