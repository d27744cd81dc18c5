"""Evaluate a trained run and film one episode.

    python -m ceril_jax.evaluate out=runs/NAME [checkpoint=best|latest] [episodes=20] [seed=123]
                                 [deterministic=true|false] [video=true] [video_decisions=100]
                                 [video_format=auto|gif|mp4] [scale=0] [fps=30]

Reloads the run's config and checkpoint, runs the policy (greedy, or sampled with
`deterministic=false`; default: the run's `eval_deterministic`) on `episodes` fresh envs
(their own seeds) and writes `evaluate.json`. With `video=true` it films the first
`video_decisions` decisions of one episode, one video frame per simulated sub-step, to
`episode.mp4` (with imageio-ffmpeg installed; `episode.gif` otherwise, or as
`video_format` says): the frame and, for event models, its events (ON blue, OFF red),
the simulated time, the action held, the decision ticks, and the projection head's
estimate of mu beside the true mu. Frames are upscaled `scale` times (0: to 320 pixels
on the short side), and `episode.png` holds four frames of it, two by two.
"""

from __future__ import annotations

import dataclasses
import json
import sys
from functools import partial
from pathlib import Path

import jax
import numpy as np

from ceril_jax import cli, viz
from ceril_jax import config as C
from ceril_jax.cli import UsageError, check
from ceril_jax.ppo import normalize as running
from ceril_jax.run_folder import Checkpoints, RunFolderError, atomic_write


@dataclasses.dataclass(frozen=True)
class Options:
    out: str = ""
    """the run folder to evaluate (required: out=runs/NAME)"""
    checkpoint: str = "best"
    """`best` (the best evaluation's checkpoint; the latest where none was saved) or `latest`"""
    episodes: int = 20
    """evaluation episodes, on fresh envs with their own seeds"""
    seed: int = 123
    """the evaluation's seed"""
    deterministic: bool | None = None
    """greedy (true) or sampled (false) actions; null: the run's `eval_deterministic`"""
    video: bool = True
    """film one episode (episode.mp4 or episode.gif, and episode.png)"""
    video_decisions: int = 100
    """decisions filmed"""
    video_format: str = "auto"
    """`auto` (MP4 with imageio-ffmpeg installed, else GIF), `gif` or `mp4`"""
    scale: int = 0
    """video frames upscaled this many times (0: to 320 pixels on the short side)"""
    fps: int = 30
    """video frames per second"""

    def __post_init__(self):
        check(bool(self.out), "out", self.out, "a run folder (out=runs/NAME)")
        check(self.checkpoint in ("best", "latest"), "checkpoint", self.checkpoint, "best or latest")
        check(self.video_format in ("auto", "gif", "mp4"), "video_format", self.video_format, "auto, gif, mp4")
        if self.video_format == "mp4" and not viz.has_ffmpeg():
            raise ValueError("video_format=mp4 needs imageio's ffmpeg plugin: pip install imageio-ffmpeg")
        for key in ("scale", "video_decisions", "episodes", "fps"):
            low = int(key != "scale")
            check(getattr(self, key) >= low, key, getattr(self, key), f"integers >= {low}")


def load_run(out: Path, checkpoint: str = "best", **overrides):
    """A run folder's `Setup` (its saved config, with `overrides`: envs, model, nothing
    compiled) and the runner state of its `best` (if any was saved, else `latest`) or
    `latest` checkpoint."""
    from ceril_jax.ppo.trainer import from_older_layout, make_setup, runner_template

    out = Path(out)
    if not (out / "config.yaml").exists():
        raise RunFolderError(f"out={out} is not a run folder: it has no config.yaml")
    try:
        cfg = C.load_saved(out / "config.yaml")
    except ValueError as e:
        raise RunFolderError(f"out={out}: {e}") from None
    ckpt = Checkpoints(out, create=False, older_layout=from_older_layout)
    manager = ckpt.best if checkpoint == "best" and ckpt.best.latest_step() is not None else ckpt.latest
    if manager.latest_step() is None:
        raise RunFolderError(
            f"out={out} has no checkpoint (checkpoints/ and best/ are empty): train it first, or resume={out}"
        )
    setup = make_setup(dataclasses.replace(cfg, **overrides))
    _, runner = ckpt.restore_latest_good(manager, runner_template(setup), set_aside=False)
    return setup, runner


def make_film(setup, max_decisions=None):
    """A jitted `film(policy_params, key) -> dict` of one evaluation episode (its first
    `max_decisions` decisions at most), stepped by the evaluation's env loop
    (`ppo.trainer.run_episodes`). Per decision k: `frames` [K, N, ...] and, for event
    models, `events` [K, N, H, W, 2] per sub-step; `valid`, `frame_time` [K, N]; `action`,
    `done`; `physics` (mu when the decision was taken) and `estimate` (the projection
    head's estimate of it, in mu's units; dropped by `film_episode` for model=state,
    which reads mu itself)."""
    from ceril_jax.ppo.trainer import make_policy, run_episodes

    env, deterministic = setup.eval_env, setup.config.eval_deterministic
    steps = min(setup.max_decisions, max_decisions or setup.max_decisions)

    def film(policy_params, key):
        def row(before, after, out, action, alive):
            frames = {
                "frames": jax.vmap(env.film_frames)(after)[0],
                "valid": after.info["frame_valid"][0],
                "frame_time": after.info["frame_time"][0],
                "action": action[0],
                "done": after.done[0],
                "physics": before.info["physics"][0],
                "estimate": running.projection_in_mu_units(policy_params.normalizer, out.projection[0]),
            }
            if env.kind.reads_events:
                frames["events"] = after.obs[0]
            return frames

        policy = make_policy(setup, policy_params, deterministic)
        return run_episodes(setup, policy, key, 1, steps, record=row)[1]

    return jax.jit(film)


def film_episode(setup, policy_params, key, max_decisions=None, film=None) -> dict:
    """One evaluation episode of the policy `policy_params` (`Runner.policy_params`) as
    numpy arrays (see `make_film`; `film`: one made before)."""
    out = jax.device_get((film or make_film(setup, max_decisions))(policy_params, key))
    if not setup.eval_env.kind.has_estimate:
        out.pop("estimate")
    return out


def video_frames(setup, film: dict, scale=None, only=None):
    """The episode video's frames, a generator (see `viz.episode_frames`)."""
    base = setup.env.base
    actions = base.num_actions if base.discrete else 0
    return viz.episode_frames(film, scale=scale, num_actions=actions, action_limit=base.action_limit(), only=only)


def still(setup, film: dict, scale=None) -> np.ndarray:
    """Four frames evenly spaced through a filmed episode, two by two (`episode.png`, and
    TensorBoard's image of an evaluation)."""
    frames = list(video_frames(setup, film, scale, only=set(viz.spread(viz.film_length(film), 4))))
    return viz.vstack([viz.hstack(frames[i : i + 2]) for i in range(0, len(frames), 2)])


def evaluate(options: Options) -> None:
    out = Path(options.out)
    overrides = {"eval_episodes": options.episodes}
    if options.deterministic is not None:
        overrides["eval_deterministic"] = options.deterministic
    try:
        setup, runner = load_run(out, options.checkpoint, **overrides)
    except RunFolderError as e:
        raise UsageError(e) from None
    from ceril_jax.ppo.trainer import evaluate as returns_of

    key = jax.random.PRNGKey(options.seed)
    returns = np.asarray(jax.jit(partial(returns_of, setup))(runner.policy_params, key))
    result = {
        "checkpoint": options.checkpoint,
        "update": int(runner.update),
        "deterministic": setup.config.eval_deterministic,
        "mean_return": float(returns.mean()),
        "std_return": float(returns.std()),
        "episodes": int(returns.size),
        "returns": returns.tolist(),
    }
    atomic_write(out / "evaluate.json", json.dumps(result, indent=1))
    if options.video:
        film = film_episode(setup, runner.policy_params, key, options.video_decisions)
        frames = video_frames(setup, film, options.scale or None)
        suffix = "" if options.video_format == "auto" else f".{options.video_format}"
        result["video"] = str(viz.write_video(out / f"episode{suffix}", frames, options.fps))
        atomic_write(out / "episode.png", viz.png_bytes(still(setup, film, options.scale or None)))
    print(json.dumps({k: v for k, v in result.items() if k != "returns"}))


def main(argv: list[str]) -> int:
    return cli.run(evaluate, Options, __doc__, argv)


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
