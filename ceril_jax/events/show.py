"""Film the event stream of a random-action episode.

    python -m ceril_jax.events.show env=cartpole steps=60 [out=outputs/events] [scale=0]

One video frame per sub-step: the grey frame, its events (ON blue, OFF red, on dark),
the simulated time and the action held. `out` without a suffix is written as MP4 when
imageio-ffmpeg is installed and as GIF otherwise (or give `.gif` / `.mp4`);
`<out>_frame.png` is the event frame of the whole episode (paper eq. 10) beside its last
frame. `scale=0` upscales to 320 pixels on the short side.
"""

from __future__ import annotations

import dataclasses
import os
import sys
from pathlib import Path

import jax
import numpy as np

from ceril_jax import cli, sim, viz
from ceril_jax import events as ev
from ceril_jax.cli import check
from ceril_jax.run_folder import atomic_write


@dataclasses.dataclass(frozen=True)
class Options:
    env: str = "cartpole"
    """a pure-JAX env: cartpole, pendulum or mountaincar"""
    steps: int = 60
    """random-action decisions filmed"""
    substeps: int = 5
    """sub-steps (frames, event bins) per decision"""
    resolution: int = 96
    """frame height and width in pixels"""
    seed: int = 0
    """the episode's seed"""
    fps: int = 30
    """video frames per second"""
    threshold: float = 0.2
    """the camera's contrast threshold C (ON and OFF)"""
    scale: int = 0
    """frames upscaled this many times (0: to 320 pixels on the short side)"""
    out: str = "outputs/events"
    """the video's path: no suffix (MP4 with imageio-ffmpeg installed, else GIF), `.gif` or `.mp4`"""

    def __post_init__(self):
        check(self.env in sim.REGISTRY, "env", self.env, str(sorted(sim.REGISTRY)))
        for key, low in (("steps", 1), ("substeps", 1), ("resolution", 8), ("fps", 1), ("scale", 0)):
            check(getattr(self, key) >= low, key, getattr(self, key), f"integers >= {low}")
        suffix = os.path.splitext(self.out)[1]
        check(suffix in ("", ".gif", ".mp4"), "out", self.out, "paths ending in .gif, .mp4 or no suffix")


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


def show(cfg: Options) -> None:
    stem = os.path.splitext(cfg.out)[0]
    volumes, frames, times, actions, base = rollout(cfg)
    scale = cfg.scale or viz.scale_for(frames.shape[1:])
    path = viz.write_video(cfg.out, video(volumes, frames, times, actions, base, scale), cfg.fps)
    png = Path(f"{stem}_frame.png")
    titles = ("last frame", "events of the whole episode")
    atomic_write(png, viz.png_bytes(viz.event_panel(frames[-1], volumes.sum(0), scale, titles)))
    print(f"wrote {path} ({len(volumes)} sub-step frames, {int(volumes.sum())} events) and {png}")


def main(argv: list[str]) -> int:
    return cli.run(show, Options, __doc__, argv)


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
