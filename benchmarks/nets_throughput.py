"""Forward and forward+backward throughput of every registered model.

    python benchmarks/nets_throughput.py [models=ceril,state] [batch=256] [resolution=64] [bins=5] [repeats=5]

A sample is one decision's input: the count volume [bins, H, W, 2] (ceril, snn), the
event frame [H, W, 2] (naturecnn_e), an RGB frame [H, W, 3] (naturecnn), or mu (state).
frames/s counts the sub-step frames a sample stands for (bins per sample). The backward
pass is the gradient of a PPO-like loss (value, log-prob, projection) and runs inside a
`lax.scan` over minibatches, as in a PPO update, where XLA CPU's `lax.conv` gradients
are slow (the models use patches + matmul instead). Medians of `repeats`.
"""

from __future__ import annotations

import sys
from dataclasses import dataclass

import jax
import jax.numpy as jnp

from ceril_jax import cli, nets
from ceril_jax.cli import check
from ceril_jax.timing import machine, median_seconds

COMPACT = {"channels": (16, 32, 32), "features": 128}


def obs_shape(name, bins, res):
    return {"volume": (bins, res, res, 2), "event_frame": (res, res, 2), "rgb": (res, res, 3), "state": (4,)}[
        nets.MODEL_INPUTS[name]
    ]


@dataclass(frozen=True)
class Options:
    models: tuple[str, ...] = tuple(sorted(nets.MODEL_INPUTS))
    """the models timed, comma-separated"""
    batch: int = 256
    """samples per minibatch"""
    minibatches: int = 4
    """scanned gradient steps per timed call"""
    resolution: int = 64
    """frame height and width"""
    bins: int = 5
    """time bins per sample (the event volume's)"""
    repeats: int = 5
    """timed calls per model (their median is printed)"""

    def __post_init__(self):
        for model in self.models:
            check(model in nets.MODEL_INPUTS, "models", model, str(sorted(nets.MODEL_INPUTS)))
        for key in ("batch", "minibatches", "resolution", "bins", "repeats"):
            check(getattr(self, key) >= 1, key, getattr(self, key), "integers >= 1")


def main(argv: list[str]) -> int:
    return cli.run(benchmark, Options, __doc__, argv)


def benchmark(args: Options) -> None:
    print(machine())
    print(f"# batch {args.batch}, {args.resolution}x{args.resolution}, {args.bins} bins; medians of {args.repeats}")
    print("| model | params | forward samples/s | forward frames/s | fwd+bwd samples/s | fwd+bwd frames/s |")
    print("|---|---|---|---|---|---|")
    rows = [(name, name, {}) for name in args.models]
    if "ceril" in args.models:  # the trainer's compact default beside the paper's size
        rows.insert(args.models.index("ceril") + 1, ("ceril", "ceril (compact: 16/32/32, 128)", COMPACT))
    for name, label, options in rows:
        shape = obs_shape(name, args.bins, args.resolution)
        spec = nets.make_model(name, obs_shape=shape, action_size=2, discrete=True, state_size=4, **options)
        params = spec.init(jax.random.PRNGKey(0), args.batch)
        n_params = sum(x.size for x in jax.tree.leaves(params))
        obs = jax.random.poisson(jax.random.PRNGKey(1), 0.05, (args.minibatches, args.batch) + shape).astype(
            jnp.float32
        )
        carry = spec.initial_carry(args.batch)
        reset = jnp.zeros(args.batch, bool)
        actions = jnp.zeros(args.batch, jnp.int32)

        def loss(p, o):
            out = spec.module.apply(p, o, carry, reset)
            return jnp.mean(out.value**2) - jnp.mean(out.policy.log_prob(actions)) + jnp.mean(jnp.abs(out.projection))

        forward = jax.jit(lambda p, o: spec.module.apply(p, o, carry, reset).value)

        @jax.jit
        def train_like(p, obs):
            def body(p, o):
                g = jax.grad(loss)(p, o)
                return jax.tree.map(lambda a, b: a - 1e-4 * b, p, g), None

            return jax.lax.scan(body, p, obs)[0]

        t_fwd = median_seconds(forward, params, obs[0], repeats=args.repeats)
        t_bwd = median_seconds(train_like, params, obs, repeats=args.repeats) / args.minibatches
        frames = args.bins
        print(
            f"| {label} | {n_params:,} | {args.batch / t_fwd:,.0f} | {args.batch * frames / t_fwd:,.0f} "
            f"| {args.batch / t_bwd:,.0f} | {args.batch * frames / t_bwd:,.0f} |",
            flush=True,
        )


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
