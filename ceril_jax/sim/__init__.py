"""Pure-JAX sub-stepped environments: `make(name, **options) -> Env`."""

from __future__ import annotations

import math
from typing import Any

from ceril_jax.sim.base import OBS_KINDS, PhysicsState, SubsteppedEnv
from ceril_jax.sim.cartpole import CartPole, CartPoleParams
from ceril_jax.sim.mountaincar import MountainCar, MountainCarParams
from ceril_jax.sim.pendulum import Pendulum, PendulumParams

REGISTRY: dict[str, type[SubsteppedEnv]] = {
    "cartpole": CartPole,
    "pendulum": Pendulum,
    "mountaincar": MountainCar,
}
OPTIONS = ("substeps", "resolution", "obs", "rgb", "crop", "params")


def _check_int(option: str, value: Any, minimum: int) -> int:
    if isinstance(value, bool) or not isinstance(value, (int,)) or value < minimum:
        raise ValueError(f"{option}={value!r} is invalid: allowed values are integers >= {minimum}")
    return int(value)


def validate_options(name: str, options: dict[str, Any]) -> dict[str, Any]:
    """Check every option in plain Python, so bad input fails before anything compiles."""
    if name not in REGISTRY:
        raise ValueError(f"unknown env name {name!r}: allowed values are {sorted(REGISTRY)}")
    unknown = sorted(set(options) - set(OPTIONS))
    if unknown:
        raise ValueError(f"unknown option(s) {unknown} for env {name!r}: allowed options are {list(OPTIONS)}")
    out = dict(options)
    if "substeps" in out:
        out["substeps"] = _check_int("substeps", out["substeps"], 1)
    if out.get("resolution") is not None:
        res = out["resolution"]
        res = (res, res) if isinstance(res, int) and not isinstance(res, bool) else tuple(res)
        if len(res) != 2:
            raise ValueError(f"resolution={options['resolution']!r} is invalid: allowed values are an int or (height, width) of ints >= 1")
        out["resolution"] = tuple(_check_int("resolution", r, 1) for r in res)
    if "obs" in out and out["obs"] not in OBS_KINDS:
        raise ValueError(f"obs={out['obs']!r} is invalid: allowed values are {list(OBS_KINDS)}")
    if "rgb" in out and not isinstance(out["rgb"], bool):
        raise ValueError(f"rgb={out['rgb']!r} is invalid: allowed values are True or False")
    if "crop" in out:
        crop = tuple(float(c) for c in out["crop"])
        ok = len(crop) == 4 and all(math.isfinite(c) for c in crop)
        if not ok or not (0 <= crop[0] < crop[1] <= 1 and 0 <= crop[2] < crop[3] <= 1):
            raise ValueError(
                f"crop={out['crop']!r} is invalid: allowed values are (left, right, bottom, top) "
                "fractions with 0 <= left < right <= 1 and 0 <= bottom < top <= 1"
            )
        out["crop"] = crop
    params_cls = REGISTRY[name].params_cls
    if out.get("params") is not None and not isinstance(out["params"], params_cls):
        raise ValueError(f"params must be a {params_cls.__name__} for env {name!r}")
    return out


def make(name: str, **options) -> SubsteppedEnv:
    """Build an env by name. Options: substeps (default 5), resolution (int or (H, W),
    default 64 x 64), obs ("pixels" or "state"), rgb (False: grey frames), crop
    ((left, right, bottom, top) fractions of gymnasium's screen), params (physics)."""
    options = validate_options(name, options)
    return REGISTRY[name](**options)


__all__ = [
    "make", "REGISTRY", "SubsteppedEnv", "PhysicsState",
    "CartPole", "CartPoleParams", "Pendulum", "PendulumParams", "MountainCar", "MountainCarParams",
]
