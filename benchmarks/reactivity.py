"""Reactivity, measured: how soon each kind of controller decides after a disturbance, how
often it decides at rest, and how its policy holds up, on CartPole and Pendulum.

    python benchmarks/reactivity.py [envs=cartpole,pendulum] [policies=fixed5,fixed1,random,events,random_tw,events_tw]
                                    [budget=1.0] [seeds=0,...] [episodes=20] [rate=0.5]
                                    [runs=results/reactivity] [out=docs/reactivity]

Policies, `model=ceril` at each env's preset with N = 5 sub-steps per decision interval
(trained once into `<runs>/<env>/<policy>/`, reused when finished there):
- `fixed5`: a decision every 5 sub-steps (`control.mode=fixed`);
- `fixed1`: a decision every sub-step (`control.max_substeps=1`), trained for 1/5 of the
  env steps so that it makes as many decisions (and updates) as `fixed5`;
- `random`: after a uniform 1-5 sub-steps (`control.mode=random`);
- `events`: once `control.min_events` events arrived, within 1-5 sub-steps
  (`control.mode=events`, the one-step trigger);
- `random_tw`, `events_tw`: the same with `ppo.time_weighting=true` (each decision's
  loss terms weighted by its interval).

Each policy is then evaluated (greedy) under the same disturbance seeds at every
magnitude (`sim.disturbance.*`: CartPole's pole angular velocity, Pendulum's torque
impulse, at `rate` impulses per simulated second), and at rest. Per policy and
magnitude: the median and 90th-percentile latency from an impulse to the first
decision after it, and to the first action that opposes it (CartPole: a push the way
the kick turns the pole; Pendulum: a torque against it), in sub-steps and in simulated
ms; decisions per simulated second; mean return and the share of episodes that lasted
to the time limit. Finally the controller's own latency: wall time from one new event
bin to an action, the EDeNN's streaming form (one bin, batch 1, the carry kept), median
and p99 in microseconds on this machine.

Writes, per env, `<out>_<env>.md` (the tables, the command, seeds and wall times) and
`<out>_<env>.png` (latency distributions; return against magnitude).
"""

from __future__ import annotations

import dataclasses
import json
import subprocess
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from ceril_jax import cli, plots, stats
from ceril_jax import config as C
from ceril_jax.cli import check
from ceril_jax.evaluate import load_run
from ceril_jax.ppo.trainer import make_policy, make_setup, run_episodes
from ceril_jax.table import check_tuning_seeds
from ceril_jax.timing import machine

N = 5
# Each policy's options, and the share of `budget` it trains for: `fixed1` decides N
# times as often, so 1/N of the env steps gives it fixed5's decisions (and updates).
POLICIES = {
    "fixed5": ([], 1.0),
    "fixed1": (["control.max_substeps=1"], 1.0 / N),
    "random": (["control.mode=random", "control.min_substeps=1"], 1.0),
    "events": (["control.mode=events", "control.min_substeps=1"], 1.0),
    "random_tw": (["control.mode=random", "control.min_substeps=1", "ppo.time_weighting=true"], 1.0),
    "events_tw": (["control.mode=events", "control.min_substeps=1", "ppo.time_weighting=true"], 1.0),
}
MAGNITUDES = {"cartpole": [0.5, 1.0, 2.0], "pendulum": [1.0, 2.0, 4.0]}  # rad/s kicks
RATE = 0.5  # impulses per simulated second: one every 2 s on average


def train(env: str, policy: str, seed: int, budget: float, folder: Path) -> None:
    """Train (or resume) one policy into `folder`, unless it finished there."""
    summary = folder / "eval.json"
    if summary.exists() and json.loads(summary.read_text()).get("status") == "finished":
        return
    options, share = POLICIES[policy]
    steps = int(C.preset(env, "ceril").get("total_steps", C.TrainConfig.total_steps) * budget * share)
    argv = [f"env={env}", "model=ceril", f"seed={seed}", f"sim.substeps={N}", f"total_steps={steps}"]
    argv += options + [f"out={folder}"]
    if (folder / "config.yaml").exists():
        argv = [f"resume={folder}"]
    print(f"[reactivity] python -m ceril_jax.train {' '.join(argv)}", flush=True)
    subprocess.run([sys.executable, "-m", "ceril_jax.train", *argv], check=True)


def run_folder(runs: Path, env: str, policy: str, seed: int, first_seed: int) -> Path:
    """`runs/<env>/<policy>` for the seed whose reactivity is measured, `<policy>-seed<n>` beside it."""
    return runs / env / (policy if seed == first_seed else f"{policy}-seed{seed}")


def training_row(policy: str, folders: list[Path]) -> dict:
    """A policy's training over its seeds: final and best evaluation, decisions, env steps, wall."""
    runs = [json.loads((f / "eval.json").read_text()) for f in folders]
    final = [r["mean_return"] for r in runs]
    return dict(
        policy=policy,
        final=stats.mean_ci(final),
        finals=final,
        best=float(np.mean([r["best_mean_return"] for r in runs])),
        updates=float(np.mean([r["updates"] for r in runs])),
        env_steps=float(np.mean([r["env_steps"] for r in runs])),
        wall_min=float(np.mean([r["wall_s"] for r in runs])) / 60,
    )


def training_table(rows: list[dict]) -> list[str]:
    lines = [
        "| policy | final return: mean [95% CI] | finals | best evaluation (mean) | updates | env steps | wall per run |",
        "|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        mean, low, high = r["final"]
        lines.append(
            f"| {r['policy']} | {mean:.1f} [{low:.1f}, {high:.1f}] | {', '.join(f'{v:.1f}' for v in r['finals'])} "
            f"| {r['best']:.1f} | {r['updates']:.0f} | {r['env_steps'] / 1e3:.0f}k | {r['wall_min']:.1f} min |"
        )
    return lines


def record(setup, policy_params, episodes: int, seed: int) -> dict:
    """Greedy episodes of `setup`'s evaluation envs (their disturbances included), by the
    evaluation's env loop: per decision the clock after it (sub-steps), the action,
    whether the episode was alive, the per-sub-step impulses, the reward."""

    def row(before, state, out, action, alive):
        return dict(
            clock=state.info["substep"],
            action=action,
            alive=alive,
            impulse=state.info.get("frame_impulse", jnp.zeros(state.info["frame_substep"].shape)),  # none at rest
            frame_clock=state.info["frame_substep"],
            reward=state.reward * alive,
            terminated=state.info["terminated"],
        )

    @jax.jit
    def run(key):
        policy = make_policy(setup, policy_params, deterministic=True)
        return run_episodes(setup, policy, key, episodes, setup.max_decisions, record=row)[1]

    return jax.tree.map(np.asarray, run(jax.random.PRNGKey(seed)))


def opposes(env: str, impulse: float, action) -> bool:
    """Whether `action` pushes against an impulse of this sign."""
    if env == "cartpole":  # a kick turning the pole right (+) is caught by pushing right (1)
        return int(action) == (1 if impulse > 0 else 0)
    return float(np.ravel(action)[0]) * impulse < 0


def latencies(env: str, rows: dict) -> dict:
    """Per impulse: sub-steps to the first decision after it and to the first opposing action."""
    to_decision, to_opposing = [], []
    decisions, episodes = rows["clock"].shape
    for e in range(episodes):
        clocks = rows["clock"][:, e]
        for k in range(decisions):
            if not rows["alive"][k, e]:
                break
            for j in np.flatnonzero(rows["impulse"][k, e]):
                hit = rows["frame_clock"][k, e, j] - 1  # the impulse kicked the sub-step ending there
                impulse = rows["impulse"][k, e, j]
                # the decision taken when decision k ends sees it first
                to_decision.append(clocks[k] - hit)
                for later in range(k + 1, decisions):
                    if not rows["alive"][later, e]:
                        break
                    if opposes(env, impulse, rows["action"][later, e]):
                        to_opposing.append(clocks[later - 1] - hit)
                        break
    return {"decision": np.array(to_decision, float), "opposing": np.array(to_opposing, float)}


def summary(env: str, rows: dict, substep_dt: float) -> dict:
    lat = latencies(env, rows)
    alive = rows["alive"] > 0
    lived = rows["clock"].max(axis=0)  # sub-steps each episode lasted
    q = lambda x, p: float(np.percentile(x, p)) if x.size else float("nan")  # noqa: E731
    return dict(
        impulses=int(lat["decision"].size),
        decision_median=q(lat["decision"], 50),
        decision_p90=q(lat["decision"], 90),
        opposing_median=q(lat["opposing"], 50),
        opposing_p90=q(lat["opposing"], 90),
        decisions_per_s=float(alive.sum() / (lived.sum() * substep_dt)),
        mean_return=float(rows["reward"].sum(axis=0).mean()),
        survived=float(np.mean(~rows["terminated"].max(axis=0).astype(bool))),
        latencies=lat,
    )


def controller_latency(setup, params, repeats: int = 2000) -> tuple[float, float]:
    """Wall time (us) from one event bin to an action: the agent on one bin, batch 1,
    its carry kept (the streaming form), jitted; median and p99 of `repeats`."""
    obs_shape = setup.model.obs_shape  # [N, H, W, 2]
    one_bin = jnp.zeros((1, 1) + tuple(obs_shape[1:]), jnp.float32)
    valid = jnp.ones((1, 1), bool)

    @jax.jit
    def act(carry, x):
        out = setup.agent.apply(params, x, carry, jnp.zeros(1, bool), valid)
        return out.carry, out.policy.mode()

    carry = setup.model.initial_carry(1)
    carry, action = jax.block_until_ready(act(carry, one_bin))
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        carry, action = jax.block_until_ready(act(carry, one_bin))
        times.append(time.perf_counter() - t0)
    return float(np.median(times) * 1e6), float(np.percentile(times, 99) * 1e6)


@dataclass(frozen=True)
class Options:
    envs: tuple[str, ...] = ("cartpole", "pendulum")
    """the envs, comma-separated: a report each"""
    policies: tuple[str, ...] = tuple(POLICIES)
    """the policies, comma-separated"""
    budget: float = 1.0
    """each policy's env steps: this fraction of its env's preset budget (times its own share)"""
    seeds: tuple[int, ...] = (0,)
    """training seeds (tuning seeds only): each policy is trained on every one (the training table), its reactivity measured on the first"""
    episodes: int = 20
    """greedy episodes per policy and magnitude"""
    rate: float = RATE
    """impulses per simulated second under disturbance"""
    runs: str = "results/reactivity"
    """the run folders, `<runs>/<env>/<policy>`"""
    out: str = "docs/reactivity"
    """the reports' prefix: `<out>_<env>.md` and `.png`"""

    def __post_init__(self):
        for env in self.envs:
            check(env in MAGNITUDES, "envs", env, str(list(MAGNITUDES)))
        for policy in self.policies:
            check(policy in POLICIES, "policies", policy, str(list(POLICIES)))
        check(bool(self.seeds), "seeds", self.seeds, "one seed or more")
        check_tuning_seeds("seeds", self.seeds)
        check(
            self.budget > 0 and self.rate > 0 and self.episodes >= 1,
            "budget/rate/episodes",
            (self.budget, self.rate, self.episodes),
            "> 0",
        )


def main(argv: list[str]) -> int:
    return cli.run(benchmark, Options, __doc__, argv)


def benchmark(args: Options) -> None:
    for env in args.envs:
        t_start = time.perf_counter()
        lines, figure = measure(env, args)
        lines.append(f"Wall time: {(time.perf_counter() - t_start) / 60:.1f} min")
        out = Path(f"{args.out}_{env}")
        out.parent.mkdir(parents=True, exist_ok=True)
        out.with_suffix(".md").write_text("\n".join(lines) + "\n")
        plot(figure, env, out.with_suffix(".png"))
        print("\n".join(lines))


def measure(env: str, args) -> tuple[list[str], dict]:
    """Train what is missing, then one env's reactivity table (the first seed's policies
    under every magnitude), its controller latency and its training table."""
    lines = [f"# Reactivity: {env}\n\n`python benchmarks/{Path(__file__).name} {' '.join(sys.argv[1:])}`\n"]
    lines += [machine(), ""]
    lines += [
        "| policy | magnitude | impulses | to decision: median / p90 (sub-steps; ms) "
        "| to opposing action: median / p90 (ms) | decisions per s | return | survived |",
        "|---|---|---|---|---|---|---|---|",
    ]
    figure, training, latency = {}, [], []
    for policy in args.policies:
        folders = [run_folder(Path(args.runs), env, policy, seed, args.seeds[0]) for seed in args.seeds]
        for seed, folder in zip(args.seeds, folders):
            train(env, policy, seed, args.budget, folder)
        training.append(training_row(policy, folders))
        # The trained parameters, then a trainer per magnitude (its envs disturbed).
        trained, runner = load_run(folders[0], "latest", eval_episodes=args.episodes)
        for magnitude in [0.0] + MAGNITUDES[env]:
            disturbance = C.DisturbanceConfig(rate=args.rate if magnitude else 0.0, magnitude=magnitude)
            cfg = trained.config
            setup = make_setup(dataclasses.replace(cfg, sim=dataclasses.replace(cfg.sim, disturbance=disturbance)))
            dt_ms = setup.env.base.substep_dt * 1000
            s = summary(env, record(setup, runner.policy_params, args.episodes, seed=1000), dt_ms / 1000)
            figure[(policy, magnitude)] = s
            lat = (
                f"{s['decision_median']:.1f} / {s['decision_p90']:.1f}; "
                f"{s['decision_median'] * dt_ms:.0f} / {s['decision_p90'] * dt_ms:.0f}"
            )
            opp = f"{s['opposing_median'] * dt_ms:.0f} / {s['opposing_p90'] * dt_ms:.0f}"
            lines.append(
                f"| {policy} | {magnitude:g} | {s['impulses']} | {lat if magnitude else '-'} "
                f"| {opp if magnitude else '-'} | {s['decisions_per_s']:.1f} | {s['mean_return']:.1f} "
                f"| {s['survived']:.0%} |"
            )
        if policy == "events":
            median, p99 = controller_latency(setup, runner.params)
            latency.append(f"Controller latency ({policy}, one bin, batch 1): median {median:.0f} us, p99 {p99:.0f} us")
    lines += [""] + latency + ["", f"Training, seeds {', '.join(map(str, args.seeds))}:", ""]
    return lines + training_table(training) + [""], figure


def plot(figure: dict, env: str, path: Path) -> None:
    """One env's figure: the latency distribution at the strongest impulse, and the
    return against the impulse's magnitude, per policy (`figure[(policy, magnitude)]`)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(2, 1, figsize=(5.0, 7.0), dpi=110)
    for i, policy in enumerate(POLICIES):
        mags = sorted(m for (p, m) in figure if p == policy)
        if not mags:
            continue
        strongest = figure[(policy, mags[-1])]["latencies"]["decision"]
        if strongest.size:
            axes[0].hist(strongest, bins=np.arange(0, 12) - 0.5, histtype="step", color=f"C{i}", label=policy)
        axes[1].plot(mags, [figure[(policy, m)]["mean_return"] for m in mags], "o-", color=f"C{i}", label=policy)
    axes[0].set(title=f"{env}: impulse to next decision", xlabel="sub-steps", ylabel="impulses")
    axes[1].set(title=f"{env}: return under disturbance", xlabel="impulse magnitude", ylabel="mean return")
    for ax in axes:
        ax.grid(alpha=0.3)
        ax.legend(fontsize=7)
    plots.write_png(fig, path)


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
