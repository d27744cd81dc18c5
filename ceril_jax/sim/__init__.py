"""Sub-stepped environments: `make(name, **options) -> Env`.

Pure-JAX CartPole, Pendulum and MountainCar, and any gymnasium env with `rgb_array`
rendering through the host bridge: `make("gym:Acrobot-v1")`, `make("pong")`.
"""

from __future__ import annotations

import math
from typing import Any

from ceril_jax.cli import check_int
from ceril_jax.registry import is_bridged
from ceril_jax.sim import gym_bridge
from ceril_jax.sim.base import OBS_KINDS, Disturbance, FrameEnv, PhysicsState, SubsteppedEnv
from ceril_jax.sim.cartpole import CartPole, CartPoleParams
from ceril_jax.sim.gym_bridge import GymBridge
from ceril_jax.sim.mountaincar import MountainCar, MountainCarParams
from ceril_jax.sim.pendulum import Pendulum, PendulumParams

REGISTRY: dict[str, type[SubsteppedEnv]] = {
    "cartpole": CartPole,
    "pendulum": Pendulum,
    "mountaincar": MountainCar,
}
OPTIONS = ("substeps", "resolution", "obs", "rgb", "crop", "params", "disturbance")
BRIDGE_OPTIONS = ("substeps", "resolution", "obs", "rgb", "crop", "gym_kwargs", "physics_index", "shard_axis")


def validate_options(name: str, options: dict[str, Any], prefix: str = "") -> dict[str, Any]:
    """Check every option in plain Python, so bad input fails before anything compiles.
    Each error names the option as the caller spells it: `prefix` + its name (the config
    passes "sim.", so that `sim.crop=...` is named as typed)."""
    bridged = is_bridged(name)
    if name not in REGISTRY and not bridged:
        raise ValueError(
            f"unknown env name {name!r}: allowed values are {sorted(REGISTRY) + sorted(gym_bridge.PRESETS)} or 'gym:<gymnasium id>'"
        )
    allowed, other, kind = (
        (BRIDGE_OPTIONS, OPTIONS, "pure-JAX") if bridged else (OPTIONS, BRIDGE_OPTIONS, "host-bridged")
    )
    unknown = sorted(set(options) - set(allowed))
    for option in unknown:
        if option in other:
            raise ValueError(
                f"{prefix}{option}={options[option]!r} is invalid for env {name!r}: it is an option of {kind} envs only"
            )
    if unknown:
        raise ValueError(f"unknown option(s) {unknown} for env {name!r}: allowed options are {list(allowed)}")
    out = dict(options)
    if "substeps" in out:
        out["substeps"] = check_int(f"{prefix}substeps", out["substeps"], 1)
    if out.get("resolution") is not None:
        res = out["resolution"]
        res = (res, res) if isinstance(res, int) and not isinstance(res, bool) else tuple(res)
        if len(res) != 2:
            raise ValueError(
                f"{prefix}resolution={options['resolution']!r} is invalid: allowed values are an int or (height, width) of ints >= 1"
            )
        out["resolution"] = tuple(check_int(f"{prefix}resolution", r, 1) for r in res)
    if "obs" in out and out["obs"] not in OBS_KINDS:
        raise ValueError(f"{prefix}obs={out['obs']!r} is invalid: allowed values are {list(OBS_KINDS)}")
    if "rgb" in out and not isinstance(out["rgb"], bool):
        raise ValueError(f"{prefix}rgb={out['rgb']!r} is invalid: allowed values are True or False")
    if "crop" in out:
        crop = tuple(float(c) for c in out["crop"])
        ok = len(crop) == 4 and all(math.isfinite(c) for c in crop)
        if not ok or not (0 <= crop[0] < crop[1] <= 1 and 0 <= crop[2] < crop[3] <= 1):
            raise ValueError(
                f"{prefix}crop={out['crop']!r} is invalid: allowed values are (left, right, bottom, top) "
                "fractions with 0 <= left < right <= 1 and 0 <= bottom < top <= 1"
            )
        out["crop"] = crop
    if bridged:
        if not isinstance(out.get("gym_kwargs", {}) or {}, dict):
            raise ValueError(
                f"{prefix}gym_kwargs={out['gym_kwargs']!r} is invalid: allowed values are a dict of gymnasium.make options"
            )
        out["physics_index"] = tuple(out.get("physics_index", ()) or ())
        if not isinstance(out.get("shard_axis") or "", str):
            raise ValueError(
                f"{prefix}shard_axis={out['shard_axis']!r} is invalid: allowed values are None or a mesh axis name"
            )
        gym_bridge.probe(name, out.get("gym_kwargs"), out["physics_index"])  # the id exists and renders rgb_array
        return out
    params_cls = REGISTRY[name].params_cls
    if out.get("params") is not None and not isinstance(out["params"], params_cls):
        raise ValueError(f"{prefix}params must be a {params_cls.__name__} for env {name!r}")
    if out.get("disturbance") is not None:
        check_disturbance(name, out["disturbance"], prefix)
    return out


def check_disturbance(name: str, d: Disturbance, prefix: str = "") -> None:
    """A `Disturbance` for env `name`: finite numbers, rate >= 0, a target it has."""
    if not isinstance(d, Disturbance):
        raise ValueError(f"{prefix}disturbance={d!r} is invalid: allowed values are a sim.Disturbance")
    for field in ("rate", "magnitude"):
        value = getattr(d, field)
        if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
            raise ValueError(f"{prefix}disturbance.{field}={value!r} is invalid: allowed values are finite numbers")
    if d.rate < 0:
        raise ValueError(
            f"{prefix}disturbance.rate={d.rate!r} is invalid: allowed values are >= 0 (impulses per second)"
        )
    targets = list(REGISTRY[name].DISTURBANCE_TARGETS)
    if d.target not in ("", *targets):
        raise ValueError(
            f"{prefix}disturbance.target={d.target!r} is invalid for env {name!r}: allowed values are {targets}"
        )


def make(name: str, **options) -> FrameEnv:
    """Build an env by name. Options: substeps (default 5; 4 host frames for bridged
    envs), resolution (int or (H, W), default 64 x 64, Pong 84 x 84), obs ("pixels" or
    "state"), rgb (False: grey frames), crop ((left, right, bottom, top) fractions of
    the screen), params (pure-JAX physics), disturbance (pure-JAX: impulses at random
    times, a `Disturbance`) or, bridged, gym_kwargs (`gymnasium.make`
    options), physics_index (the components of mu to keep, e.g. `PONG_LABELS`) and
    shard_axis (a mesh axis whose shards each step their own host envs)."""
    options = validate_options(name, options)
    if is_bridged(name):
        return GymBridge(name, **options)
    return REGISTRY[name](**options)


__all__ = [
    "make",
    "REGISTRY",
    "GymBridge",
    "is_bridged",
    "FrameEnv",
    "SubsteppedEnv",
    "PhysicsState",
    "Disturbance",
    "CartPole",
    "CartPoleParams",
    "Pendulum",
    "PendulumParams",
    "MountainCar",
    "MountainCarParams",
]
