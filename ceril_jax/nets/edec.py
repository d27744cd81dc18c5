"""EDeC (event decay convolution) layers and the EDeNN encoder.

EDeC: a spatial convolution shared over time bins, then a first-order recurrence over the
bins with one learned decay per output channel (the CERiL paper, Walters & Hadfield, section
"Continuous time feature encoding": K(x, y) alpha^(z - t)):

    y_0 = conv(x_0) + d * h_prev,   y_t = conv(x_t) + d * y_(t-1),   out_t = y_t + bias

with d = softsign(w) in (-1, 1). The convolutions of all bins run at once (time folded
into the batch) and only the cheap elementwise decay is scanned: unrolled for a few bins
(one fused loop, forward and backward), else `lax.scan` or, since the recurrence is
linear, `lax.associative_scan`. `step` is the streaming form, one bin at a time, with
the carry h kept between decisions.
"""

from __future__ import annotations

from collections.abc import Sequence

import flax.linen as nn
import jax
import jax.numpy as jnp

from ceril_jax.nets.layers import (
    SPARSE_BLOCKS,
    Conv,
    block_sparse_applies,
    block_sparse_conv2d,
    conv2d,
    conv_output_size,
    relu_init,
    time_major_mask,
)

RECURRENCES = ("auto", "unroll", "associative", "scan")
UNROLL_LIMIT = 16  # "auto" unrolls sequences of up to this many bins, else associative


def decay_recurrence(z, h0, d, method: str = "auto", valid=None, starts=None):
    """y_t = z_t + d * y_(t-1) over axis 1 of z [B, T, ...], with y_(-1) = h0 [B, ...].

    `valid` [B, T] marks the bins that hold time: an invalid bin (after an irregular
    decision interval ended) leaves y unchanged instead of decaying it. `starts` [B, T]
    marks bins where an episode starts inside the sequence: the history before is cut.
    """
    if method not in RECURRENCES:
        raise ValueError(f"recurrence={method!r} is invalid: allowed values are {list(RECURRENCES)}")
    if method == "auto":
        method = "unroll" if z.shape[1] <= UNROLL_LIMIT else "associative"
    if method == "unroll":
        # Straight-line code on the batch-major arrays: XLA fuses the few steps into
        # one loop, forward and backward, with no transposes to time-major and back
        # (for N = 5 bins it halved the encoder update's recurrence cost here).
        mask = lambda m, t: m[:, t].reshape((-1,) + (1,) * (z.ndim - 2))
        h, ys = h0, []
        for t in range(z.shape[1]):
            z_t, a_t = z[:, t], d
            if valid is not None:
                z_t, a_t = jnp.where(mask(valid, t), z_t, 0.0), jnp.where(mask(valid, t), a_t, 1.0)
            if starts is not None:
                a_t = jnp.where(mask(starts, t), 0.0, a_t)
            h = z_t + a_t * h
            ys.append(h)
        return jnp.stack(ys, axis=1)
    z = jnp.moveaxis(z, 1, 0)
    a = jnp.broadcast_to(d, z.shape)
    if valid is not None:
        v = time_major_mask(valid, z.ndim)
        a = jnp.where(v, a, 1.0)
        z = jnp.where(v, z, 0.0)
    if starts is not None:
        a = jnp.where(time_major_mask(starts, z.ndim), 0.0, a)
    if method == "scan":

        def body(h, x):
            z_t, a_t = x
            h = z_t + a_t * h
            return h, h

        _, y = jax.lax.scan(body, h0, (z, a))
    else:  # associative
        z = z.at[0].add(a[0] * h0)

        def combine(left, right):  # composition of affine maps h -> a h + b
            return left[0] * right[0], right[0] * left[1] + right[1]

        _, y = jax.lax.associative_scan(combine, (a, z))
    return jnp.moveaxis(y, 0, 1)


def decay_weight_init(low: float = -1.0, high: float = 1.0):
    """Uniform init of the decay weight w; the authors' U(-1, 1) gives |d| <= 0.5, a
    memory of about one bin. A range such as (1, 19) starts at d in (0.5, 0.95)."""

    def init(key, shape, dtype=jnp.float32):
        return jax.random.uniform(key, shape, dtype, low, high)

    return init


class EDeC(nn.Module):
    features: int
    kernel: int
    stride: int
    partial: bool = False  # partial convolution: mask empty inputs, renormalise by valid taps
    recurrence: str = "auto"
    decay_init: tuple[float, float] = (-1.0, 1.0)  # range of the decay weight w at init
    padding: str = "valid"
    sparse_blocks: int = 0  # > 0: the input is mostly zeros (events): see layers.block_sparse_conv2d

    def setup(self):
        self.conv = Conv(self.features, self.kernel, self.stride, self.padding, self.sparse_blocks)
        self.decay_weight = self.param("decay", decay_weight_init(*self.decay_init), (self.features,))
        self.bias = self.param("bias", nn.initializers.zeros, (self.features,))

    def decay(self):
        w = self.decay_weight
        return w / (1.0 + jnp.abs(w))

    def spatial(self, x):
        if not self.partial:
            return self.conv(x)
        x = x.astype(jnp.float32)
        mask = jnp.any(x != 0, axis=-1, keepdims=True).astype(x.dtype)
        taps = conv2d(mask, jnp.ones((self.kernel, self.kernel, 1, 1), x.dtype), self.stride, self.padding)
        return jnp.where(taps > 0, self.conv(x) * (self.kernel**2 / jnp.maximum(taps, 1.0)), 0.0)

    @property
    def block_sparse(self) -> bool:
        """Whether the convolution gathers occupied blocks (layers.block_sparse_conv2d)."""
        return block_sparse_applies(self.kernel, self.stride, self.sparse_blocks) and not self.partial

    def spatial_with_integral(self, x, h0, decay, valid=None, starts=None):
        """`spatial` of [x, I], I_t = decay * I_(t-1) + x_t[0] - x_t[1] from I_(-1) = h0
        [B, H, W, 1] (EDeNN's `integrate`), without forming I: the convolution is linear,
        so conv(I_t) = decay * conv(I_(t-1)) + conv(x_t, [w_I, -w_I]), the same recurrence
        run on the convolved events from conv(h0). The events are sparse, I is not (it
        holds every edge that moved since the episode began): the events go through the
        block-sparse path with twice the output channels, and only h0 is convolved, once
        per call instead of once per bin. The same sums as the explicit channel, in
        another order; the kernel is the explicit channel's, [k, k, C + 1, F]."""
        cin, f = x.shape[-1], self.features
        w = self.conv.kernel_weights(cin + 1)
        w_integral = w[..., cin:, :]
        w_signed = jnp.concatenate([w_integral, -w_integral] + [jnp.zeros_like(w_integral)] * (cin - 2), axis=2)
        both = block_sparse_conv2d(
            x, jnp.concatenate([w[..., :cin, :], w_signed], -1), self.stride, self.sparse_blocks, self.padding
        )
        z_h0 = block_sparse_conv2d(h0, w_integral, self.stride, self.sparse_blocks, self.padding)
        return both[..., :f] + decay_recurrence(both[..., f:], z_h0, decay, self.recurrence, valid, starts)

    def __call__(self, x, carry, valid=None, starts=None, integral=None):
        """x [B, T, H, W, C], carry [B, Ho, Wo, F] -> (out [B, T, Ho, Wo, F], new carry).
        `integral` = (h0, decay): x's event integral as one more input channel (EDeNN's
        `integrate`), read through `spatial_with_integral` (a block-sparse layer only)."""
        if integral is None:
            z = self.spatial(x)
        else:
            z = self.spatial_with_integral(x, *integral, valid, starts)
        y = decay_recurrence(z, carry, self.decay(), self.recurrence, valid, starts)
        return y + self.bias, y[:, -1]

    def step(self, x_t, carry):
        """Streaming: one bin x_t [B, H, W, C] -> (out [B, Ho, Wo, F], new carry)."""
        y = self.spatial(x_t) + self.decay() * carry
        return y + self.bias, y


def stack_shapes(height: int, width: int, channels, kernels, strides, padding: str = "valid"):
    """Output (H, W, C) of every layer of a conv stack."""
    shapes = []
    for c, k, s in zip(channels, kernels, strides):
        height, width = conv_output_size(height, k, s, padding), conv_output_size(width, k, s, padding)
        shapes.append((height, width, c))
    return shapes


def zero_carry(batch: int, height: int, width: int, channels, kernels, strides, padding: str = "valid"):
    return tuple(jnp.zeros((batch,) + s) for s in stack_shapes(height, width, channels, kernels, strides, padding))


def reset_carry(carry, reset):
    """Zero the carry of the batch entries where `reset` [B] is true (an episode starts)."""
    return jax.tree.map(lambda c: jnp.where(reset.reshape((-1,) + (1,) * (c.ndim - 1)), 0.0, c), carry)


class EDeNN(nn.Module):
    """Stacked EDeC + ReLU; the last bin flattened, Dense -> features, ReLU."""

    channels: Sequence[int] = (32, 64, 64)
    kernels: Sequence[int] = (8, 4, 3)
    strides: Sequence[int] = (4, 2, 1)
    features: int = 512
    partial: bool = False
    recurrence: str = "auto"
    # Decay weight init range: (low, high) for every layer, or one pair per layer
    # (low_0, high_0, low_1, high_1, ...), e.g. a long memory in the first layer only.
    decay_init: tuple[float, ...] = (-1.0, 1.0)
    padding: str = "valid"  # "same" keeps a spatial map to the last layer on small frames
    # > 0: an extra input channel, a fixed leaky integral of the signed events with this
    # decay per bin (a log-intensity change image in units of C, Scheerlinck et al.'s
    # direct integration). It holds where static edges are, which the learned decays,
    # trained through one decision at a time, do not keep.
    integrate: float = 0.0
    # > 0: the first layer reads the event volume through a block-sparse convolution
    # that gathers at most this many occupied stride x stride blocks per bin, with the
    # dense convolution as the exact fallback when a batch holds a fuller bin. 0: dense.
    sparse_blocks: int = SPARSE_BLOCKS

    def decay_ranges(self) -> list[tuple[float, float]]:
        bounds, n = tuple(self.decay_init), len(self.channels)
        if len(bounds) == 2:
            return [bounds] * n
        if len(bounds) != 2 * n:
            raise ValueError(f"decay_init={bounds!r} is invalid: allowed values are (low, high) or {n} such pairs")
        return [bounds[2 * i : 2 * i + 2] for i in range(n)]

    @nn.compact
    def __call__(self, x, carry, reset, valid=None, starts=None, every: int = 0):
        """x [B, T, H, W, C]; carry: one array per layer; reset [B] bool; valid [B, T]
        (optional) the bins inside the decision interval; starts [B, T] (optional) bins
        where an episode starts, for a sequence of several decisions.

        Returns (features [B, F] at the last bin, new carry); with `every` = N > 0,
        the features at the end of every N bins [B, T / N, F] (one per decision of a
        sequence) in place of the last bin's.
        """
        carry = reset_carry(carry, reset)
        sparse = [self.sparse_blocks] + [0] * (len(self.channels) - 1)  # later layers' inputs are dense
        layers = [
            EDeC(c, k, s, self.partial, self.recurrence, tuple(init), self.padding, b, name=f"edec_{i}")
            for i, (c, k, s, init, b) in enumerate(
                zip(self.channels, self.kernels, self.strides, self.decay_ranges(), sparse)
            )
        ]
        h, new_carry, first_integral = x, [], None
        if self.integrate:
            decay = jnp.full((1,), self.integrate)
            signed = x[..., :1].astype(jnp.float32) - x[..., 1:2]
            integral = decay_recurrence(signed, carry[0], decay, self.recurrence, valid, starts)
            new_carry.append(integral[:, -1])
            if layers[0].block_sparse:  # through the first layer's linearity (EDeC.spatial_with_integral)
                first_integral = (carry[0], decay)
            else:
                h = jnp.concatenate([x.astype(jnp.float32), integral], axis=-1)
            carry = carry[1:]
        for i, layer in enumerate(layers):
            y, c_new = layer(h, carry[i], valid, starts, first_integral if i == 0 else None)
            h = nn.relu(y)
            new_carry.append(c_new)
        dense = nn.Dense(self.features, kernel_init=relu_init, name="dense")
        b = h.shape[0]
        last = h[:, every - 1 :: every] if every else h[:, -1:]
        features = nn.relu(dense(last.reshape(b, last.shape[1], -1)))
        return (features if every else features[:, 0]), tuple(new_carry)

    def initial_carry(self, batch: int, height: int, width: int):
        layers = zero_carry(batch, height, width, self.channels, self.kernels, self.strides, self.padding)
        return ((jnp.zeros((batch, height, width, 1)),) if self.integrate else ()) + layers
