"""Traced programs kept on disk (`compile_cache.compile_program`): read back only for the
key and the arguments they were traced for, with the numbers of the program traced in
Python. The CLI's use of them: tests/test_train.py (a second run)."""

import jax
import jax.numpy as jnp
import numpy as np

from ceril_jax import compile_cache


def test_a_traced_program_is_read_back_only_for_its_key_and_arguments(tmp_path, monkeypatch):
    monkeypatch.setattr(compile_cache, "_folder", [tmp_path])
    traces = []

    def f(tree):
        traces.append(1)  # once per Python trace
        return {"y": jnp.sin(tree["x"]) * tree["scale"], "total": tree["x"].sum()}

    x = {"x": jnp.linspace(0.0, 1.0, 5), "scale": jnp.float32(3.0)}
    want = {"y": np.sin(np.linspace(0.0, 1.0, 5, dtype=np.float32)) * np.float32(3.0), "total": 2.5}

    first, read = compile_cache.compile_program(jax.jit(f), (x,), "k")
    assert not read and len(traces) == 1 and len(list((tmp_path / "traced").iterdir())) == 1
    again, read = compile_cache.compile_program(jax.jit(f), (x,), "k")
    assert read and len(traces) == 1  # read from disk: f is not traced again
    for run in (first, again):
        out = run(x)
        np.testing.assert_allclose(out["y"], want["y"], rtol=1e-6)
        assert float(out["total"]) == want["total"]
    np.testing.assert_array_equal(again(x)["y"], jax.jit(f)(x)["y"])  # the same program as traced in Python

    other_shape = {"x": jnp.linspace(0.0, 1.0, 6), "scale": jnp.float32(3.0)}
    for key, args in (("another key", (x,)), ("k", (other_shape,)), (None, (x,))):
        _, read = compile_cache.compile_program(jax.jit(f), args, key)
        assert not read, (key, args)
    assert len(list((tmp_path / "traced").iterdir())) == 3  # no key: nothing kept


def test_without_a_folder_nothing_is_kept(monkeypatch):
    """Before `enable` (no folder) a key keeps nothing: the same call again reads nothing back."""
    monkeypatch.setattr(compile_cache, "_folder", [])
    for _ in range(2):
        run, read = compile_cache.compile_program(jax.jit(lambda v: v + 1.0), (jnp.zeros(2),), "k")
        assert not read and run(jnp.ones(2)).tolist() == [2.0, 2.0]
