"""The paper's step figure for every env: what one decision looks like to each model.

    python -m ceril_jax.demo [out=outputs/demo.png] [decision=10] [accumulate=6] [seed=0] [scale=0]

One row per env, at its preset's frame geometry, sub-steps and event thresholds, after
`decision` random-action decisions: the RGB frame (what NatureCNN reads), the events of
that one decision (what the EDeNN integrates, and NatureCNN-e's event frame), and the
events of the last `accumulate` decisions together, where the motion shows. `scale=0`
upscales every frame to 320 pixels on the short side.
"""

from __future__ import annotations

import dataclasses
import sys
from pathlib import Path

import jax
import numpy as np

from ceril_jax import cli, sim, viz
from ceril_jax import config as C
from ceril_jax import events as ev
from ceril_jax.cli import check
from ceril_jax.run_folder import atomic_write


@dataclasses.dataclass(frozen=True)
class Options:
    out: str = "outputs/demo.png"
    """the figure's path"""
    decision: int = 10
    """the decision shown, after this many random-action decisions"""
    accumulate: int = 6
    """decisions whose events the third column adds up"""
    seed: int = 0
    """the episodes' seed"""
    scale: int = 0
    """frames upscaled this many times (0: to 320 pixels on the short side)"""

    def __post_init__(self):
        for key, low in (("decision", 1), ("accumulate", 1), ("scale", 0)):
            check(getattr(self, key) >= low, key, getattr(self, key), f"integers >= {low}")


def decisions(name: str, count: int, seed: int):
    """`count` random-action decisions of env `name` at its preset: the RGB frames
    [count, N, H, W, 3], the event volumes [count, N, H, W, 2] and the decision times."""
    cfg = C.from_dict({**C.preset(name, "ceril"), "env": name})
    options = dict(substeps=cfg.sim.substeps, resolution=(cfg.sim.height, cfg.sim.width), crop=cfg.sim.crop)
    rgb_env = sim.make(name, rgb=True, **options)
    thresholds = dict(threshold_pos=cfg.events.threshold_pos, threshold_neg=cfg.events.threshold_neg)
    event_env = ev.wrap(sim.make(name, **options), ev.EventConfig(**thresholds))

    @jax.jit
    def run(key):
        k_reset, k_actions = jax.random.split(key)
        if rgb_env.discrete:
            actions = jax.random.randint(k_actions, (count,), 0, rgb_env.num_actions)
        else:
            actions = jax.random.uniform(k_actions, (count, 1), minval=-2.0, maxval=2.0)

        def body(states, a):
            rgb, events = rgb_env.step(states[0], a), event_env.step(states[1], a)
            return (rgb, events), (rgb.obs, events.obs, events.info["time"], events.done)

        return jax.lax.scan(body, (rgb_env.reset(k_reset), event_env.reset(k_reset)), actions)[1]

    return jax.device_get(run(jax.random.PRNGKey(seed)))


def env_row(name: str, decision: int, accumulate: int, seed: int, scale: int) -> np.ndarray:
    rgb, volumes, times, done = decisions(name, decision, seed)
    last = int(np.argmax(done > 0)) if np.any(done > 0) else decision - 1  # the episode's last decision
    first = max(0, last - accumulate + 1)
    frame = rgb[last, -1]
    scale = scale or viz.scale_for(frame.shape)
    panels = [
        viz.titled(viz.upscale(viz.frame_rgb(frame), scale), f"RGB frame, t = {float(times[last]):.2f} s"),
        viz.titled(viz.outlined(viz.upscale(viz.events_rgb(volumes[last].sum(0)), scale)), "events of this decision"),
        viz.titled(
            viz.outlined(viz.upscale(viz.events_rgb(volumes[first : last + 1].sum((0, 1))), scale)),
            f"events of the last {last - first + 1} decisions",
        ),
    ]
    row = viz.hstack(panels)
    n = volumes.shape[1]
    header = viz.text_strip(
        row.shape[1], [f"{name}: decision {last + 1} (random actions), {n} sub-steps a decision"], 18
    )
    return viz.vstack([header, row, viz.legend(row.shape[1])])


def demo(cfg: Options) -> None:
    rows = [env_row(n, cfg.decision, cfg.accumulate, cfg.seed, cfg.scale) for n in sim.REGISTRY]
    out = Path(cfg.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    atomic_write(out, viz.png_bytes(viz.vstack(rows, gap=3 * viz.GAP)))
    print(f"wrote {out}: {', '.join(sim.REGISTRY)}, decision {cfg.decision}, {cfg.accumulate} decisions accumulated")


def main(argv: list[str]) -> int:
    return cli.run(demo, Options, __doc__, argv)


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
