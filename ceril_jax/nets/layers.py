"""Shared building blocks: a convolution written as patches + matmul, and initialisers.

XLA's CPU backend runs gradients of `lax.conv` inside `lax.scan` / while loops 9-30x
slower than outside one (measured on the development machine: a 16-channel k8 s4 conv on
5 x 256 frames of 32 x 64, 619 ms against 69 ms per gradient), and a PPO update is exactly
such a loop. The same convolution as matmuls over strided views of the input has no such
trap, matches `lax.conv` to float32 round-off, and its gradient is matmuls plus pads.
All convolutions of the package go through `conv2d`.
"""

from __future__ import annotations

import math

import flax.linen as nn
import jax
import jax.numpy as jnp

# Orthogonal initialisation, as stable-baselines3 and PureJaxRL use for PPO networks.
relu_init = nn.initializers.orthogonal(math.sqrt(2))
policy_init = nn.initializers.orthogonal(0.01)
value_init = nn.initializers.orthogonal(1.0)


PADDINGS = ("valid", "same")
# Block capacity per image of the event models' first convolution (block_sparse_conv2d):
# a CartPole bin at 40 x 80 occupies 3-5 of its 200 4 x 4 blocks on average, 15 at most.
SPARSE_BLOCKS = 32


def conv_output_size(size: int, kernel: int, stride: int, padding: str = "valid") -> int:
    """VALID padding, as NatureCNN (PyTorch's default of no padding), or SAME (ceil(size /
    stride), as `lax.conv`'s "SAME": small frames keep a spatial map to the last layer)."""
    if padding == "same":
        return -(-size // stride)
    if padding != "valid":
        raise ValueError(f"padding={padding!r} is invalid: allowed values are {list(PADDINGS)}")
    if size < kernel:
        raise ValueError(f"input size {size} is smaller than the kernel {kernel}")
    return (size - kernel) // stride + 1


def same_padding(x, kernel: int, stride: int):
    """Zero-pad the spatial axes of x [..., H, W, C] as `lax.conv`'s "SAME" does."""
    pads = []
    for size in x.shape[-3:-1]:
        total = max((conv_output_size(size, kernel, stride, "same") - 1) * stride + kernel - size, 0)
        pads.append((total // 2, total - total // 2))
    return jnp.pad(x, [(0, 0)] * (x.ndim - 3) + pads + [(0, 0)])


def patches(x, kernel: int, stride: int):
    """[..., H, W, C] -> [..., Ho, Wo, k * k * C], ordered (ky, kx, c) like a flax kernel."""
    h, w = x.shape[-3], x.shape[-2]
    ho, wo = conv_output_size(h, kernel, stride), conv_output_size(w, kernel, stride)
    cols = []
    for i in range(kernel):
        for j in range(kernel):
            cols.append(x[..., i : i + stride * (ho - 1) + 1 : stride, j : j + stride * (wo - 1) + 1 : stride, :])
    return jnp.concatenate(cols, axis=-1)


def space_to_depth(x, kernel_weights, stride: int):
    """Rewrite a stride-s conv with k % s == 0 as a stride-1 conv with kernel k / s on
    s x s blocks: a few large slices instead of k * k small strided ones (7x faster for
    NatureCNN's first layer here)."""
    k, _, cin, cout = kernel_weights.shape
    m = k // stride
    ho = conv_output_size(x.shape[-3], k, stride)
    wo = conv_output_size(x.shape[-2], k, stride)
    eh, ew = stride * (ho - 1) + k, stride * (wo - 1) + k  # the rows and columns used
    lead = x.shape[:-3]
    x = x[..., :eh, :ew, :].reshape(lead + (eh // stride, stride, ew // stride, stride, cin))
    x = jnp.swapaxes(x, -4, -3).reshape(lead + (eh // stride, ew // stride, stride * stride * cin))
    w = kernel_weights.reshape(m, stride, m, stride, cin, cout).transpose(0, 2, 1, 3, 4, 5)
    return x, w.reshape(m, m, stride * stride * cin, cout)


def conv2d(x, kernel_weights, stride: int, padding: str = "valid"):
    """Convolution of x [..., H, W, Cin] with weights [k, k, Cin, Cout]: a sum of one
    matmul per kernel tap over shifted (strided) views of x. Measured here, this is
    1.4-2.7x faster than one matmul over concatenated patches, forward and backward."""
    k = kernel_weights.shape[0]
    if padding == "same":
        x = same_padding(x, k, stride)
    if stride > 1 and k % stride == 0:
        x, kernel_weights = space_to_depth(x, kernel_weights, stride)
        k, stride = k // stride, 1
    ho = conv_output_size(x.shape[-3], k, stride)
    wo = conv_output_size(x.shape[-2], k, stride)
    out = 0.0
    for i in range(k):
        for j in range(k):
            view = x[..., i : i + stride * (ho - 1) + 1 : stride, j : j + stride * (wo - 1) + 1 : stride, :]
            out = out + view @ kernel_weights[i, j]
    return out


def block_sparse_conv2d(x, kernel_weights, stride: int, capacity: int, padding: str = "valid"):
    """`conv2d` for inputs that are mostly zeros, such as event counts.

    With k % s == 0 every output reads whole s x s blocks of the input (m = k / s per
    axis), and each block feeds the m x m outputs around it. So each image's occupied
    blocks (at most `capacity`, found in raster order) are gathered, multiplied by the
    kernel once ([s s C] x [m m F]) and added into the outputs they reach: the products of
    conv2d less the zero blocks', summed in another order. When some image of the batch
    has more occupied blocks than `capacity`, the dense `conv2d` runs instead (one
    `lax.cond` for the batch), so the result is exact either way.
    """
    k, _, cin, cout = kernel_weights.shape
    if padding == "same":
        x = same_padding(x, k, stride)
    if capacity <= 0 or stride == 1 or k % stride:
        return conv2d(x, kernel_weights, stride)
    s, m = stride, k // stride
    ho, wo = conv_output_size(x.shape[-3], k, s), conv_output_size(x.shape[-2], k, s)
    bh, bw = ho + m - 1, wo + m - 1  # the block rows and columns the outputs read
    lead = x.shape[:-3]
    images = x.reshape((-1,) + x.shape[-3:])[:, : bh * s, : bw * s]
    n = images.shape[0]
    blocks = images.reshape(n, bh, s, bw, s * cin)  # a pure reshape: [image, row, y in block, column, (x in block, c)]
    occupied = jnp.any(blocks != 0, axis=(2, 4)).reshape(n, bh * bw)

    def sparse():
        rows = jnp.arange(n)[:, None]
        # Block ids in slots 0..capacity-1; a free slot holds the id bh * bw, a zero block.
        slot = jnp.where(occupied, jnp.cumsum(occupied, axis=1) - 1, capacity)
        ids = (
            jnp.full((n, capacity + 1), bh * bw, jnp.int32)
            .at[rows, slot]
            .set(jnp.arange(bh * bw, dtype=jnp.int32)[None])
        )
        by, bx = ids[:, :capacity] // bw, ids[:, :capacity] % bw
        padded = jnp.pad(blocks, ((0, 0), (0, 1), (0, 0), (0, 0), (0, 0)))  # block row bh: zeros
        gathered = padded[rows, by, :, bx, :].reshape(n, capacity, s * s * cin)  # (y, x, c) in block
        # kernel [(i, y), (j, x), c, F] -> [(y, x, c), (i, j, F)]: tap (i, j) of block (by, bx) is output (by - i, bx - j)
        w = kernel_weights.reshape(m, s, m, s, cin, cout).transpose(1, 3, 4, 0, 2, 5).reshape(s * s * cin, m * m * cout)
        products = (gathered @ w).reshape(n, capacity, m, m, cout)
        taps = jnp.arange(m)
        # Targets outside the output (edge blocks, free slots) are dropped; negative ones
        # are moved past the end first (indexing would wrap them around).
        oy, ox = by[:, :, None] - taps, bx[:, :, None] - taps
        oy, ox = jnp.where(oy < 0, ho, oy), jnp.where(ox < 0, wo, ox)
        out = jnp.zeros((n, ho, wo, cout), products.dtype)
        return out.at[rows[:, :, None, None], oy[:, :, :, None], ox[:, :, None, :]].add(products, mode="drop")

    out = jax.lax.cond(
        jnp.max(jnp.sum(occupied, axis=1)) <= capacity, sparse, lambda: conv2d(images, kernel_weights, s)
    )
    return out.reshape(lead + out.shape[1:])


class Conv(nn.Module):
    """A bias-free convolution through `conv2d` (the callers add their own bias); with
    `sparse_blocks` > 0 through `block_sparse_conv2d`, for inputs that are mostly zeros."""

    features: int
    kernel: int
    stride: int
    padding: str = "valid"
    sparse_blocks: int = 0

    @nn.compact
    def __call__(self, x):
        w = self.param("kernel", relu_init, (self.kernel, self.kernel, x.shape[-1], self.features))
        if self.sparse_blocks:
            return block_sparse_conv2d(x, w, self.stride, self.sparse_blocks, self.padding)
        return conv2d(x, w, self.stride, self.padding)


def time_major_mask(valid, ndim: int):
    """valid [B, T] -> [T, B, 1, ...] with `ndim` axes, to mask time-major arrays."""
    return jnp.moveaxis(valid, 1, 0).reshape(valid.shape[1], valid.shape[0], *([1] * (ndim - 2)))


def mlp(x, sizes, activation=nn.tanh, name_prefix="dense"):
    """Hidden Dense layers with `activation` (the PPO heads' tanh MLPs)."""
    for i, size in enumerate(sizes):
        x = activation(nn.Dense(size, kernel_init=relu_init, name=f"{name_prefix}_{i}")(x))
    return x
