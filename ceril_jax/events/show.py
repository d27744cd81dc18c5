"""Visualise the event stream of an episode: a red/blue event-frame PNG and a GIF/MP4.

    python -m ceril_jax.events.show env=cartpole steps=60 out=outputs/events_cartpole.gif

Each video frame shows one sub-step: the grey frame on the left, its events on the right
(ON events blue, OFF events red, on white). The PNG is the event frame of the whole
episode (paper eq. 10). Actions are random; MP4 needs imageio's ffmpeg plugin.
"""

from __future__ import annotations

import os
import sys

import imageio.v3 as iio
import jax
import numpy as np
from omegaconf import OmegaConf

from ceril_jax import events as ev
from ceril_jax import sim

DEFAULTS = {
    "env": "cartpole",
    "steps": 60,
    "substeps": 5,
    "resolution": 96,
    "seed": 0,
    "fps": 30,
    "threshold": 0.2,
    "out": "outputs/events.gif",
}

ON, OFF = np.array([30, 80, 220], np.float32), np.array([220, 40, 40], np.float32)


def event_image(frame) -> np.ndarray:
    """[H, W, 2] ON/OFF counts -> [H, W, 3] uint8: blue where ON dominates, red for OFF."""
    frame = np.asarray(frame, np.float32)
    on, off = np.minimum(frame[..., 0], 3) / 3, np.minimum(frame[..., 1], 3) / 3
    img = 255 * np.ones(frame.shape[:2] + (3,), np.float32)
    img = img * (1 - on[..., None]) + ON * on[..., None]
    img = img * (1 - off[..., None]) + OFF * off[..., None]
    return img.astype(np.uint8)


def rollout(cfg):
    env = ev.wrap(
        sim.make(cfg.env, substeps=cfg.substeps, resolution=cfg.resolution),
        ev.EventConfig(threshold_pos=cfg.threshold, threshold_neg=cfg.threshold),
        keep_frames=True,
    )
    base = env.unwrapped

    @jax.jit
    def run(key):
        k0, k1 = jax.random.split(key)
        if base.discrete:
            actions = jax.random.randint(k1, (cfg.steps,), 0, base.num_actions)
        else:
            actions = jax.random.uniform(k1, (cfg.steps, 1), minval=-2.0, maxval=2.0)

        def body(state, a):
            state = env.step(state, a)
            return state, (state.obs, state.info["frames"], state.info["frame_valid"])

        return jax.lax.scan(body, env.reset(k0), actions)[1]

    volumes, frames, valid = (np.asarray(x) for x in run(jax.random.PRNGKey(cfg.seed)))
    keep = valid.reshape(-1)
    return volumes.reshape((-1,) + volumes.shape[2:])[keep], frames.reshape((-1,) + frames.shape[2:])[keep]


def main(argv: list[str]) -> None:
    cfg = OmegaConf.merge(OmegaConf.create(DEFAULTS), OmegaConf.from_dotlist(argv))
    unknown = set(cfg) - set(DEFAULTS)
    if unknown:
        raise SystemExit(f"unknown key(s) {sorted(unknown)}: allowed keys are {sorted(DEFAULTS)}")
    if cfg.env not in sim.REGISTRY:
        raise SystemExit(f"env={cfg.env!r} is invalid: allowed values are {sorted(sim.REGISTRY)}")
    volumes, frames = rollout(cfg)
    grey = np.repeat((frames[..., None] * 255).astype(np.uint8), 3, axis=-1)
    video = np.stack([np.concatenate([g, event_image(v)], axis=1) for g, v in zip(grey, volumes)])
    os.makedirs(os.path.dirname(cfg.out) or ".", exist_ok=True)
    if cfg.out.endswith(".gif"):
        iio.imwrite(cfg.out, video, duration=1000 / cfg.fps, loop=0)
    else:
        iio.imwrite(cfg.out, video, fps=cfg.fps)
    png = os.path.splitext(cfg.out)[0] + "_frame.png"
    iio.imwrite(png, event_image(volumes.sum(0)))
    print(f"wrote {cfg.out} ({len(video)} sub-step frames, {int(volumes.sum())} events) and {png}")


if __name__ == "__main__":
    main(sys.argv[1:])
