"""Render a short random-action rollout of each env and save the frames as one PNG.

python -m ceril_jax.demo [out=outputs/demo.png] [steps=6] [substeps=5] [resolution=64]
"""

from __future__ import annotations

import os
import sys

import imageio.v3 as iio
import jax
import numpy as np
from omegaconf import OmegaConf

from ceril_jax import sim

DEFAULTS = {"out": "outputs/demo.png", "steps": 6, "substeps": 5, "resolution": 64, "seed": 0}


def rollout_frames(name: str, steps: int, substeps: int, resolution: int, seed: int) -> np.ndarray:
    env = sim.make(name, substeps=substeps, resolution=resolution)

    @jax.jit
    def run(key):
        k0, k1 = jax.random.split(key)
        if env.discrete:
            actions = jax.random.randint(k1, (steps,), 0, env.num_actions)
        else:
            actions = jax.random.uniform(k1, (steps, 1), minval=-2.0, maxval=2.0)
        return jax.lax.scan(lambda s, a: (env.step(s, a),) * 2, env.reset(k0), actions)[1].obs

    return np.asarray(run(jax.random.PRNGKey(seed))).reshape(steps * substeps, resolution, resolution)


def main(argv: list[str]) -> None:
    cfg = OmegaConf.merge(OmegaConf.create(DEFAULTS), OmegaConf.from_dotlist(argv))
    unknown = set(cfg) - set(DEFAULTS)
    if unknown:
        raise SystemExit(f"unknown key(s) {sorted(unknown)}: allowed keys are {sorted(DEFAULTS)}")
    rows = [
        np.concatenate(list(rollout_frames(n, cfg.steps, cfg.substeps, cfg.resolution, cfg.seed)), axis=1)
        for n in sim.REGISTRY
    ]
    image = (np.concatenate(rows, axis=0) * 255).astype(np.uint8)
    os.makedirs(os.path.dirname(cfg.out) or ".", exist_ok=True)
    iio.imwrite(cfg.out, image)
    print(f"wrote {cfg.out}: {', '.join(sim.REGISTRY)} x {cfg.steps * cfg.substeps} sub-step frames")


if __name__ == "__main__":
    main(sys.argv[1:])
