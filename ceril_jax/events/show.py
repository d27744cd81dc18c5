"""Film the event stream of a random-action episode.

    python -m ceril_jax.events.show env=cartpole steps=60 [out=outputs/events] [scale=0]

One video frame per sub-step: the grey frame, its events (ON blue, OFF red, on dark),
the simulated time and the action held. `out` without a suffix is written as MP4 when
imageio-ffmpeg is installed and as GIF otherwise (or give `.gif` / `.mp4`);
`<out>_frame.png` is the event frame of the whole episode (paper eq. 10) beside its last
frame. `scale=0` upscales to 320 pixels on the short side.
"""

from __future__ import annotations

import os
import sys
from pathlib import Path

import jax
import numpy as np
from omegaconf import OmegaConf

from ceril_jax import events as ev
from ceril_jax import sim, viz
from ceril_jax.run_folder import atomic_write

DEFAULTS = {
    "env": "cartpole",
    "steps": 60,
    "substeps": 5,
    "resolution": 96,
    "seed": 0,
    "fps": 30,
    "threshold": 0.2,
    "scale": 0,
    "out": "outputs/events",
}


def rollout(cfg):
    """Per valid sub-step: event volumes [T, H, W, 2], frames [T, H, W], times [T], actions [T, ...]."""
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
            return state, (state.obs, state.info["frames"], state.info["frame_time"], state.info["frame_valid"])

        return jax.lax.scan(body, env.reset(k0), actions)[1], actions

    (volumes, frames, times, valid), actions = jax.device_get(run(jax.random.PRNGKey(cfg.seed)))
    keep = valid.reshape(-1)
    per_substep = np.repeat(actions, cfg.substeps, axis=0)

    def flat(x):
        return x.reshape((-1,) + x.shape[2:])[keep]

    return flat(volumes), flat(frames), flat(times), per_substep[keep], base


def video(volumes, frames, times, actions, base, scale):
    limit = 2.0  # the random torques' range
    for volume, frame, t, a in zip(volumes, frames, times, actions):
        panel = viz.event_panel(frame, volume, scale)
        held = f"{int(a)} (of 0..{base.num_actions - 1})" if base.discrete else f"{float(np.ravel(a)[0]):+.2f}"
        text = viz.text_strip(panel.shape[1], [f"t = {t:6.3f} s    random action {held}"])
        bar = viz.action_bar(panel.shape[1], a, base.num_actions if base.discrete else 0, limit)
        yield viz.vstack([panel, text, bar])


def main(argv: list[str]) -> None:
    cfg = OmegaConf.merge(OmegaConf.create(DEFAULTS), OmegaConf.from_dotlist(argv))
    unknown = set(cfg) - set(DEFAULTS)
    if unknown:
        raise SystemExit(f"unknown key(s) {sorted(unknown)}: allowed keys are {sorted(DEFAULTS)}")
    if cfg.env not in sim.REGISTRY:
        raise SystemExit(f"env={cfg.env!r} is invalid: allowed values are {sorted(sim.REGISTRY)}")
    if not isinstance(cfg.scale, int) or cfg.scale < 0:
        raise SystemExit(f"scale={cfg.scale!r} is invalid: allowed values are integers >= 0")
    stem, suffix = os.path.splitext(cfg.out)
    if suffix not in ("", ".gif", ".mp4"):
        raise SystemExit(
            f"out={cfg.out!r} is invalid: allowed suffixes are .gif, .mp4 or none (MP4 if imageio-ffmpeg is installed)"
        )
    volumes, frames, times, actions, base = rollout(cfg)
    scale = cfg.scale or viz.scale_for(frames.shape[1:])
    path = viz.write_video(cfg.out, video(volumes, frames, times, actions, base, scale), cfg.fps)
    png = Path(f"{stem}_frame.png")
    titles = ("last frame", "events of the whole episode")
    atomic_write(png, viz.png_bytes(viz.event_panel(frames[-1], volumes.sum(0), scale, titles)))
    print(f"wrote {path} ({len(volumes)} sub-step frames, {int(volumes.sum())} events) and {png}")


if __name__ == "__main__":
    main(sys.argv[1:])
