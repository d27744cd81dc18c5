"""What return can a MountainCar-v0 policy reach? The minimum-time policy by value iteration.

    python experiments/mountaincar_optimum.py [grid=900] [episodes=200] [seed=0]

MountainCar's reward is -1 per step until the flag, so the best policy is the one that
reaches it in the fewest steps from each start. Value iteration on a position x velocity
grid over `ceril_jax.sim`'s MountainCar at one sub-step (gymnasium's dynamics, tested
against gymnasium; bilinear interpolation between grid points) gives the minimum number
of steps to the goal; its greedy policy then drives gymnasium's own `MountainCar-v0` for
`episodes` seeded episodes (the env's start distribution: position uniform in [-0.6,
-0.4], velocity 0). Prints the mean return and its spread: the
reference against which a learned policy's return (and the solved threshold -110) reads.
"""

from __future__ import annotations

import sys
from dataclasses import dataclass

import jax
import jax.numpy as jnp
import numpy as np

from ceril_jax import cli, sim
from ceril_jax.cli import check

# One gymnasium step of the package's MountainCar (tested equal to gymnasium's at substeps=1).
ENV = sim.make("mountaincar", substeps=1, obs="state")
P = ENV.params


@jax.jit
def successors(x, v):
    """Position, velocity and goal reached after each of the three actions: [3, ...] each."""

    def after(action):
        q = ENV.advance(jnp.stack([x, v]), action, P, 1.0)
        return q[0], q[1], ENV.is_terminal(q, P)

    return jax.vmap(after)(jnp.arange(3))


class Grid:
    def __init__(self, n: int):
        self.n = n
        self.steps_to_goal = np.zeros((n, n))

    def value(self, x, v):
        """Bilinear interpolation of the steps-to-goal table at (x, v)."""
        fx = (x - P.min_position) / (P.max_position - P.min_position) * (self.n - 1)
        fv = (v + P.max_speed) / (2 * P.max_speed) * (self.n - 1)
        i = np.clip(np.floor(fx).astype(int), 0, self.n - 2)
        j = np.clip(np.floor(fv).astype(int), 0, self.n - 2)
        a, b = fx - i, fv - j
        t = self.steps_to_goal
        return (
            (1 - a) * (1 - b) * t[i, j]
            + a * (1 - b) * t[i + 1, j]
            + (1 - a) * b * t[i, j + 1]
            + a * b * t[i + 1, j + 1]
        )

    def action_values(self, after):
        """Steps to the goal after each of the three actions, from `successors`' output."""
        x2, v2, goal = (np.asarray(a, np.float64) for a in after)
        return 1.0 + np.where(goal, 0.0, self.value(x2, v2))

    def solve(self, tol: float = 1e-6, max_iters: int = 2000) -> int:
        xs = np.linspace(P.min_position, P.max_position, self.n, dtype=np.float32)
        vs = np.linspace(-P.max_speed, P.max_speed, self.n, dtype=np.float32)
        after = successors(*np.meshgrid(xs, vs, indexing="ij"))  # the same every iteration
        for it in range(max_iters):
            new = self.action_values(after).min(0)
            change = np.max(np.abs(new - self.steps_to_goal))
            self.steps_to_goal = new
            if change < tol:
                return it + 1
        raise RuntimeError(f"value iteration did not converge in {max_iters} iterations (last change {change})")

    def act(self, x, v) -> int:
        return int(np.argmin(self.action_values(successors(jnp.float32(x), jnp.float32(v)))))


@dataclass(frozen=True)
class Options:
    grid: int = 900
    """grid points per axis"""
    episodes: int = 200
    """gymnasium episodes of the greedy policy"""
    seed: int = 0
    """the first episode's seed (then seed + 1, ...)"""

    def __post_init__(self):
        check(
            self.grid >= 2 and self.episodes >= 1,
            "grid/episodes",
            (self.grid, self.episodes),
            "grid >= 2, episodes >= 1",
        )


def main(argv: list[str]) -> int:
    return cli.run(benchmark, Options, __doc__, argv)


def benchmark(args: Options) -> None:
    import gymnasium as gym

    grid = Grid(args.grid)
    iterations = grid.solve()
    env = gym.make("MountainCar-v0")
    returns = []
    for episode in range(args.episodes):
        obs, _ = env.reset(seed=args.seed + episode)
        total, done = 0.0, False
        while not done:
            obs, reward, terminated, truncated, _ = env.step(grid.act(*obs))
            total += reward
            done = terminated or truncated
        returns.append(total)
    returns = np.array(returns)
    print(f"# MountainCar-v0, value iteration on a {args.grid} x {args.grid} grid ({iterations} iterations)")
    print(
        f"greedy policy over {args.episodes} gymnasium episodes (seeds {args.seed}-{args.seed + args.episodes - 1}): "
        f"return {returns.mean():.1f} +- {returns.std():.1f} (min {returns.min():.0f}, max {returns.max():.0f}), "
        f"{np.mean(returns <= -200):.0%} at the 200-step limit"
    )


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
