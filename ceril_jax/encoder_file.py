"""An encoder's parameters as a file, for a run to start from (`init_encoder=`).

The file holds a model's body (the encoder and its projection head: every parameter but
the actor-critic heads) in flax's msgpack, with the env and model it was trained for.
`experiments/pretrain_encoder.py` writes one from a projection-only run; a fresh run
with `init_encoder=FILE` takes its body from it (its heads, optimiser states and envs
start as without it), and a resumed run takes everything from its checkpoint.
A file shipped with the package (in `ceril_jax/assets/`) is named without a folder
(`init_encoder=NAME.encoder`); none ships yet.
"""

from __future__ import annotations

from pathlib import Path

import jax
import numpy as np
from flax import serialization, traverse_util

ASSETS = Path(__file__).resolve().parent / "assets"


class EncoderFileError(ValueError):
    """`init_encoder=` names no file, or one that does not fit the run (a bad option:
    the CLI prints it and exits 2, before anything is written or compiled)."""


def resolve(name: str) -> Path:
    """The file `init_encoder=name` reads: `name` itself where it exists, else the
    package's asset of that name; `EncoderFileError` naming the option where neither does."""
    path = Path(name)
    if path.is_file():
        return path
    shipped = ASSETS / name
    if path.name == name and shipped.is_file():
        return shipped
    shipped_names = sorted(p.name for p in ASSETS.glob("*.encoder")) if ASSETS.is_dir() else []
    raise EncoderFileError(
        f"init_encoder={name!r} is invalid: no file {path.absolute()}"
        + (f" and no such asset in {ASSETS} (shipped: {shipped_names})" if path.name == name else "")
    )


def save(path: Path, body, env: str, model: str) -> None:
    """Write `body` (the body parameters, see `ppo.losses.split_params`) for `env` and `model`."""
    tree = {"env": env, "model": model, "body": jax.tree.map(np.asarray, body)}
    Path(path).write_bytes(serialization.msgpack_serialize(tree))


def load_matching(name: str, env: str, model: str, template):
    """The body parameters in `init_encoder=name`, checked against the run's: the same
    env and model, and every array of `template` (the run's body, arrays or shapes) there
    with its shape and dtype. `EncoderFileError` naming the option and the first difference."""
    path = resolve(name)
    try:
        tree = serialization.msgpack_restore(path.read_bytes())
    except Exception as e:  # msgpack raises several types on a file that is not one
        raise EncoderFileError(
            f"init_encoder={name!r} is invalid: {path} is no encoder file ({type(e).__name__})"
        ) from None
    if not isinstance(tree, dict) or not {"env", "model", "body"} <= set(tree):
        raise EncoderFileError(f"init_encoder={name!r} is invalid: {path} is no encoder file (no env, model and body)")
    if (tree["env"], tree["model"]) != (env, model):
        raise EncoderFileError(
            f"init_encoder={name!r} is invalid: it was trained for env={tree['env']} model={tree['model']}, "
            f"not env={env} model={model}"
        )
    stored = traverse_util.flatten_dict(tree["body"]) if isinstance(tree["body"], dict) else {}
    picked = {}
    for keys, leaf in sorted(traverse_util.flatten_dict(template).items()):
        found = np.asarray(stored[keys]) if keys in stored else None
        if found is None or found.shape != tuple(leaf.shape) or found.dtype != leaf.dtype:
            raise EncoderFileError(
                f"init_encoder={name!r} is invalid: its {'/'.join(keys)} is "
                f"{'missing' if found is None else f'{found.dtype}{list(found.shape)}'}, the run's is "
                f"{leaf.dtype}{list(leaf.shape)} (an encoder of other settings: sizes, frames, bins)"
            )
        picked[keys] = found  # a file's extra entries are not read
    return traverse_util.unflatten_dict(picked)
