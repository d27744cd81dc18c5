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
from functools import partial
from typing import NamedTuple

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np

# Orthogonal initialisation, as stable-baselines3 and PureJaxRL use for PPO networks.
relu_init = nn.initializers.orthogonal(math.sqrt(2))
policy_init = nn.initializers.orthogonal(0.01)
value_init = nn.initializers.orthogonal(1.0)


PADDINGS = ("valid", "same")
# Block budget of the event models' first convolution (block_sparse_conv2d), per image on
# average over the batch: a CartPole bin at 40 x 80 occupies about 6 of its 200 4 x 4
# blocks on average (16 at most), a decision's event frame 8, the carried integral 11
# (Pendulum's 36 of 256: convolved densely then, once a decision).
SPARSE_BLOCKS = 16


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


def block_sparse_applies(kernel: int, stride: int, capacity: int) -> bool:
    """Whether `block_sparse_conv2d` gathers blocks for this geometry (else it is `conv2d`)."""
    return capacity > 0 and stride > 1 and kernel % stride == 0


def block_sparse_conv2d(x, kernel_weights, stride: int, capacity: int, padding: str = "valid"):
    """`conv2d` for inputs that are mostly zeros, such as event counts.

    With k % s == 0 every output reads whole s x s blocks of the input (m = k / s per
    axis), and each block feeds the m x m outputs around it. So the batch's occupied
    blocks (a budget of `capacity` per image on average, found in raster order) are
    gathered, multiplied by the kernel once ([s s C] x [m m F]) and added into the outputs
    they reach: the products of conv2d less the zero blocks', summed in another order.
    When the batch holds more occupied blocks than its budget, the dense `conv2d` runs
    instead (one `lax.cond` for the batch), so the result is exact either way.

    x may be an integer array (event counts kept compact): blocks are found and gathered
    in its own dtype and converted after the gather, and x gets no gradient then.
    """
    k, x = kernel_weights.shape[0], jnp.asarray(x)
    if padding == "same":
        x = same_padding(x, k, stride)
    if not block_sparse_applies(k, stride, capacity):
        return _dense(x, kernel_weights, stride)
    images = x.reshape((-1,) + x.shape[-3:])
    out = _block_sparse(images, kernel_weights, stride, capacity)
    return out.reshape(x.shape[:-3] + out.shape[1:])


class _BlockPlan(NamedTuple):
    """Where a batch's occupied blocks are: `fits` (their number within the budget), and
    for each slot of the budget the block's image, row and column (a free slot: image n,
    out of range, so it gathers zeros and its products are dropped)."""

    fits: jax.Array
    image: jax.Array
    by: jax.Array
    bx: jax.Array


def _block_grid(images, k: int, s: int):
    """images [n, H, W, C] -> the s x s blocks the outputs read, [n, bh, s, bw, s * C] (a
    reshape), and the output size (ho, wo)."""
    m = k // s
    ho, wo = conv_output_size(images.shape[1], k, s), conv_output_size(images.shape[2], k, s)
    bh, bw = ho + m - 1, wo + m - 1
    n, cin = images.shape[0], images.shape[-1]
    return images[:, : bh * s, : bw * s].reshape(n, bh, s, bw, s * cin), (ho, wo)


def _block_plan(blocks, capacity: int) -> _BlockPlan:
    """The occupied blocks of the whole batch in raster order, `capacity` per image on
    average: a budget for the batch, not for each image (a few fuller images fit)."""
    n, bh, _, bw, _ = blocks.shape
    occupied = jnp.any(blocks != 0, axis=(2, 4)).reshape(-1)
    budget = n * capacity
    ids = jnp.nonzero(occupied, size=budget, fill_value=n * bh * bw)[0].astype(jnp.int32)
    block = ids % (bh * bw)
    return _BlockPlan(_whole_batch(jnp.sum(occupied) <= budget), ids // (bh * bw), block // bw, block % bw)


def _sparse_products(blocks, plan: _BlockPlan, kernel_weights, out_size):
    """The gathered blocks times the kernel, added into the outputs they reach."""
    n, _, s, _, _ = blocks.shape
    k, _, cin, cout = kernel_weights.shape
    m, (ho, wo) = k // s, out_size
    gathered = blocks.at[plan.image, plan.by, :, plan.bx, :].get(mode="fill", fill_value=0)
    gathered = gathered.reshape(-1, s * s * cin).astype(kernel_weights.dtype)  # (y, x, c) in block
    # kernel [(i, y), (j, x), c, F] -> [(y, x, c), (i, j, F)]: tap (i, j) of block (by, bx) is output (by - i, bx - j)
    w = kernel_weights.reshape(m, s, m, s, cin, cout).transpose(1, 3, 4, 0, 2, 5).reshape(s * s * cin, m * m * cout)
    products = (gathered @ w).reshape(-1, m, m, cout)
    taps = jnp.arange(m)
    # Targets outside the output (edge blocks, free slots) are dropped; negative ones
    # are moved past the end first (indexing would wrap them around).
    oy, ox = plan.by[:, None] - taps, plan.bx[:, None] - taps
    oy, ox = jnp.where(oy < 0, ho, oy), jnp.where(ox < 0, wo, ox)
    out = jnp.zeros((n, ho, wo, cout), products.dtype)
    return out.at[plan.image[:, None, None], oy[:, :, None], ox[:, None, :]].add(products, mode="drop")


@jax.custom_batching.custom_vmap
def _whole_batch(fits):
    """`fits` as the branch of a `lax.cond`; vmapped (seeds in one program), true only
    where every member fits, so the cond stays a branch instead of running both."""
    return fits


@_whole_batch.def_vmap
def _whole_batch_vmap(axis_size, in_batched, fits):
    return jnp.all(fits), False


def _dense(images, kernel_weights, s: int):
    """The dense fallback: `conv2d` of the (padded) images, counts converted."""
    return conv2d(images.astype(kernel_weights.dtype), kernel_weights, s)


# A custom VJP, so that differentiating the `lax.cond` does not make both branches keep
# (and the untaken one zero-fill) their residuals: the backward pass takes its own branch
# from the input and the plan, and recomputes the cheap gather.
@partial(jax.custom_vjp, nondiff_argnums=(2, 3))
def _block_sparse(images, kernel_weights, s: int, capacity: int):
    return _block_sparse_fwd(images, kernel_weights, s, capacity)[0]


def _block_sparse_fwd(images, kernel_weights, s, capacity):
    blocks, out_size = _block_grid(images, kernel_weights.shape[0], s)
    plan = _block_plan(blocks, capacity)
    out = jax.lax.cond(
        plan.fits,
        lambda: _sparse_products(blocks, plan, kernel_weights, out_size),
        lambda: _dense(images, kernel_weights, s),
    )
    return out, (images, kernel_weights, plan)


def _block_sparse_bwd(s, capacity, residuals, cotangent):
    images, kernel_weights, plan = residuals
    blocks, out_size = _block_grid(images, kernel_weights.shape[0], s)
    weight_grad = lambda f: jax.vjp(f, kernel_weights)[1](cotangent)[0]  # noqa: E731
    grad_w = jax.lax.cond(
        plan.fits,
        lambda: weight_grad(lambda w: _sparse_products(blocks, plan, w, out_size)),
        lambda: weight_grad(lambda w: _dense(images, w, s)),
    )
    if jnp.issubdtype(images.dtype, jnp.inexact):  # dense either way (XLA drops it where unused)
        grad_x = jax.vjp(lambda x: _dense(x, kernel_weights, s), images)[1](cotangent)[0]
    else:
        grad_x = np.zeros(images.shape, jax.dtypes.float0)
    return grad_x, grad_w


_block_sparse.defvjp(_block_sparse_fwd, _block_sparse_bwd)


class Conv(nn.Module):
    """A bias-free convolution through `conv2d` (the callers add their own bias); with
    `sparse_blocks` > 0 through `block_sparse_conv2d`, for inputs that are mostly zeros."""

    features: int
    kernel: int
    stride: int
    padding: str = "valid"
    sparse_blocks: int = 0

    @nn.compact
    def kernel_weights(self, in_channels: int):
        """The kernel [k, k, in_channels, features] (for callers that apply it in parts)."""
        return self.param("kernel", relu_init, (self.kernel, self.kernel, in_channels, self.features))

    def __call__(self, x):
        w = self.kernel_weights(x.shape[-1])
        if self.sparse_blocks:
            return block_sparse_conv2d(x, w, self.stride, self.sparse_blocks, self.padding)
        return conv2d(x.astype(w.dtype), w, self.stride, self.padding)


def time_major_mask(valid, ndim: int):
    """valid [B, T] -> [T, B, 1, ...] with `ndim` axes, to mask time-major arrays."""
    return jnp.moveaxis(valid, 1, 0).reshape(valid.shape[1], valid.shape[0], *([1] * (ndim - 2)))


def mlp(x, sizes, activation=nn.tanh, name_prefix="dense"):
    """Hidden Dense layers with `activation` (the PPO heads' tanh MLPs)."""
    for i, size in enumerate(sizes):
        x = activation(nn.Dense(size, kernel_init=relu_init, name=f"{name_prefix}_{i}")(x))
    return x
