"""`init_encoder=`: a run starts its encoder from a file; a file that does not fit is named
before anything is written or compiled."""

import jax
import numpy as np
import pytest

from ceril_jax import config as C
from ceril_jax import encoder_file
from ceril_jax.train import main

from tiny import TINY


def _tiny_trainer(*words):
    from ceril_jax.ppo.trainer import make_train

    return make_train(C.parse(TINY + ["model=ceril", *words]))


def test_a_fresh_runner_takes_the_files_body_and_keeps_its_heads(tmp_path):
    """The body written (the init plus a known offset per array, as a trained encoder
    would differ) is what the runner holds afterwards, array for array; the heads and the
    optimiser states are those of the run without a file."""
    from ceril_jax.ppo.trainer import split_params
    from ceril_jax.train import pretrained_body, with_body

    trainer = _tiny_trainer()
    runner = trainer.init(jax.random.PRNGKey(0))
    heads, body = split_params(runner.params)
    leaves, tree = jax.tree.flatten(body)
    written = jax.tree.unflatten(tree, [np.asarray(x) + 0.5 * (i + 1) for i, x in enumerate(leaves)])
    path = tmp_path / "cartpole.encoder"
    encoder_file.save(path, written, "cartpole", "ceril")

    cfg = C.parse(TINY + ["model=ceril", f"init_encoder={path}"])
    started = with_body(runner, pretrained_body(trainer, cfg))
    got_heads, got_body = split_params(started.params)
    for want, got in zip(jax.tree.leaves(written), jax.tree.leaves(got_body)):
        np.testing.assert_array_equal(got, want)
    for want, got in zip(jax.tree.leaves((heads, runner.opt_state)), jax.tree.leaves((got_heads, started.opt_state))):
        np.testing.assert_array_equal(got, want)

    # Stacked seeds (`seeds=`): every seed's body is the file's.
    stacked = jax.tree.map(lambda x: jax.numpy.stack([x, x]), runner)
    for want, got in zip(
        jax.tree.leaves(written), jax.tree.leaves(split_params(with_body(stacked, got_body).params)[1])
    ):
        np.testing.assert_array_equal(got, np.stack([want, want]))


@pytest.fixture(scope="module")
def written_encoder(tmp_path_factory):
    """A tiny CartPole `ceril` encoder's file (its init, unchanged)."""
    from ceril_jax.ppo.trainer import split_params

    path = tmp_path_factory.mktemp("encoder") / "tiny.encoder"
    trainer = _tiny_trainer()
    encoder_file.save(path, split_params(trainer.init(jax.random.PRNGKey(0)).params)[1], "cartpole", "ceril")
    return path


@pytest.mark.parametrize(
    "words,needle",
    [
        (["env=pendulum"], "trained for env=cartpole model=ceril"),  # another env's projection
        (["net.channels=[8,8,8]"], "encoder/edec_0/bias"),  # another encoder's widths: the first array that differs
        (["sim.height=48"], "encoder/dense/kernel"),  # other frames: the flattened features' size
    ],
)
def test_an_encoder_that_does_not_fit_is_named_before_anything_is_written(
    written_encoder, words, needle, capsys, tmp_path
):
    out = tmp_path / "run"
    assert main(TINY + ["model=ceril", f"init_encoder={written_encoder}", *words, f"out={out}"]) == 2
    err = capsys.readouterr().err
    assert "init_encoder=" in err and needle in err, err
    assert not out.exists()


def test_a_missing_or_foreign_file_is_named(tmp_path, capsys):
    for name, needle in (("no_such.encoder", "no such asset"), (str(tmp_path / "x" / "y.encoder"), "no file")):
        assert main(TINY + [f"init_encoder={name}", f"out={tmp_path / 'run'}"]) == 2
        assert needle in capsys.readouterr().err
    junk = tmp_path / "junk.encoder"
    junk.write_bytes(b"not msgpack at all")
    assert main(TINY + [f"init_encoder={junk}", f"out={tmp_path / 'run'}"]) == 2
    assert "no encoder file" in capsys.readouterr().err
    assert not (tmp_path / "run").exists()
