"""Evaluate a trained run and film one episode.

    python -m ceril_jax.evaluate out=runs/NAME [checkpoint=best|latest] [episodes=20] [seed=123] [video_decisions=1000] [deterministic=true|false]

Reloads the run's config and checkpoint, runs the policy (greedy, or sampled with
`deterministic=false`; default: the run's `eval_deterministic`) on `episodes` fresh envs
(their own seeds), writes `evaluate.json` and `episode.gif`: per sub-step, the grey
frame, the events (ON blue, OFF red) for event-based models, and the action stream as a
bar underneath (its position shows the action; Pendulum: the torque).
"""

from __future__ import annotations

import dataclasses
import json
import sys
from pathlib import Path

import imageio.v3 as iio
import jax
import jax.numpy as jnp
import numpy as np
from omegaconf import OmegaConf

from ceril_jax import config as C
from ceril_jax.events.show import event_image
from ceril_jax.run_folder import Checkpoints, RunFolderError, atomic_write

DEFAULTS = {
    "out": "",
    "checkpoint": "best",
    "episodes": 20,
    "seed": 123,
    "video": True,
    "fps": 30,
    "video_decisions": 1000,
    "deterministic": None,
}


def load_run(out: Path, checkpoint: str = "best", **overrides):
    """A run folder's trainer (its saved config, with `overrides`) and the runner state
    of its `best` (if any was saved, else `latest`) or `latest` checkpoint."""
    from ceril_jax.ppo.trainer import make_train

    out = Path(out)
    if not (out / "config.yaml").exists():
        raise RunFolderError(f"out={out} is not a run folder: it has no config.yaml")
    try:
        cfg = C.from_dict(OmegaConf.to_container(OmegaConf.load(out / "config.yaml")))
    except Exception as e:
        raise RunFolderError(
            f"out={out}: config.yaml was written by an incompatible version of ceril_jax ({e})"
        ) from None
    ckpt = Checkpoints(out, create=False)
    manager = ckpt.best if checkpoint == "best" and ckpt.best.latest_step() is not None else ckpt.latest
    if manager.latest_step() is None:
        raise RunFolderError(
            f"out={out} has no checkpoint (checkpoints/ and best/ are empty): train it first, or resume={out}"
        )
    trainer = make_train(dataclasses.replace(cfg, **overrides))
    _, runner = ckpt.restore_latest_good(manager, trainer.init(jax.random.PRNGKey(cfg.seed)), set_aside=False)
    return trainer, runner


def film_episode(trainer, params, key, max_decisions=None):
    """One evaluation episode (its first `max_decisions` decisions at most), stepped as the
    trainer's evaluation steps it: grey frames, event volumes and actions per decision."""
    env = trainer.eval_env
    steps = min(trainer.max_decisions, max_decisions or trainer.max_decisions)

    @jax.jit
    def run(key):
        k_reset, key = jax.random.split(key)

        def body(carry, k):
            state, enc, reset = carry
            nxt, out, action = trainer.eval_step(params, state, enc, reset, k)
            frames = jax.vmap(lambda s: _frames(env, s))(nxt)
            return (nxt, out.carry, jnp.zeros(1, bool)), (
                nxt.obs[0],
                frames[0],
                action[0],
                nxt.info["frame_valid"][0],
                nxt.done[0],
            )

        init = (jax.vmap(env.reset)(k_reset[None]), trainer.model.initial_carry(1), jnp.ones(1, bool))
        return jax.lax.scan(body, init, jax.random.split(key, steps))[1]

    return jax.device_get(run(key))


def _frames(env, state):
    """The N frames of a step: kept by the env (host-bridged), the observation itself
    (RGB models), or re-rendered from mu (pure-JAX envs)."""
    if "frames" in state.info:
        return state.info["frames"]
    if env.input == "rgb":
        return state.obs
    if getattr(env.base, "host_backed", False):
        raise ValueError(
            f"no frames to film for model input {env.input!r} on host env {env.base.name!r}: use video=false"
        )
    return jax.vmap(env.base.render)(_q_of(env.base, state.info["frame_physics"]))


def _q_of(base, mu):
    """Internal state from mu, for rendering (Pendulum's mu is [cos, sin, theta_dot])."""
    if base.name == "pendulum":
        return jnp.stack([jnp.arctan2(mu[..., 1], mu[..., 0]), mu[..., 2]], axis=-1)
    return mu


def make_video(trainer, film) -> np.ndarray:
    obs, frames, actions, valid, done = film
    end = int(np.argmax(done > 0)) + 1 if np.any(done > 0) else len(done)
    base = trainer.env.base
    rows = []
    for k in range(end):
        for j in range(frames.shape[1]):
            if not valid[k, j]:
                continue
            frame = np.clip(frames[k, j], 0, 1)
            picture = (
                (frame * 255).astype(np.uint8)
                if frame.ndim == 3
                else np.repeat((frame[..., None] * 255).astype(np.uint8), 3, axis=-1)
            )
            parts = [picture]
            if trainer.env.input in ("volume", "event_frame"):
                parts.append(event_image(obs[k, j]))
            image = np.concatenate(parts, axis=1)
            bar = np.full((6, image.shape[1], 3), 255, np.uint8)
            a = np.asarray(actions[k]).reshape(-1)[0]
            frac = (a / max(base.num_actions - 1, 1)) if base.discrete else (np.clip(a, -2, 2) + 2) / 4
            x = int(frac * (image.shape[1] - 6))
            bar[:, x : x + 6] = (20, 20, 20)
            rows.append(np.concatenate([image, bar], axis=0))
    return np.stack(rows)


def main(argv: list[str]) -> int:
    cfg_cli = OmegaConf.merge(OmegaConf.create(DEFAULTS), OmegaConf.from_dotlist(argv))
    unknown = set(cfg_cli) - set(DEFAULTS)
    if unknown or not cfg_cli.out:
        print(f"error: give out=runs/NAME; allowed keys are {sorted(DEFAULTS)}", file=sys.stderr)
        return 2
    if cfg_cli.checkpoint not in ("best", "latest"):
        print("error: checkpoint must be 'best' or 'latest'", file=sys.stderr)
        return 2
    if cfg_cli.deterministic not in (None, True, False):
        print("error: deterministic must be true or false", file=sys.stderr)
        return 2
    out = Path(cfg_cli.out)
    overrides = {"eval_episodes": int(cfg_cli.episodes)}
    if cfg_cli.deterministic is not None:
        overrides["eval_deterministic"] = bool(cfg_cli.deterministic)
    try:
        trainer, runner = load_run(out, cfg_cli.checkpoint, **overrides)
    except RunFolderError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    returns = np.asarray(trainer.evaluate(runner.params, jax.random.PRNGKey(cfg_cli.seed)))
    result = {
        "checkpoint": cfg_cli.checkpoint,
        "update": int(runner.update),
        "deterministic": trainer.config.eval_deterministic,
        "mean_return": float(returns.mean()),
        "std_return": float(returns.std()),
        "episodes": int(returns.size),
        "returns": returns.tolist(),
    }
    atomic_write(out / "evaluate.json", json.dumps(result, indent=1))
    if cfg_cli.video:
        film = film_episode(trainer, runner.params, jax.random.PRNGKey(cfg_cli.seed), int(cfg_cli.video_decisions))
        video = make_video(trainer, film)
        iio.imwrite(out / "episode.gif", video, duration=1000 / cfg_cli.fps, loop=0)
        result["video"] = str(out / "episode.gif")
    print(json.dumps({k: v for k, v in result.items() if k != "returns"}))
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
