"""Shared building blocks: a convolution written as patches + matmul, and initialisers.

XLA's CPU backend runs gradients of `lax.conv` inside `lax.scan` / while loops 9-30x
slower than outside one (measured here, see REFERENCE.md), and a PPO update is exactly
such a loop. The same convolution as strided slices ("patches") and one matmul has no
such trap, matches `lax.conv` to float32 round-off, and its gradient is a matmul plus
pads. All convolutions of the package go through `conv2d`.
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


def conv_output_size(size: int, kernel: int, stride: int) -> int:
    """VALID padding, as NatureCNN (PyTorch's default of no padding)."""
    if size < kernel:
        raise ValueError(f"input size {size} is smaller than the kernel {kernel}")
    return (size - kernel) // stride + 1


def patches(x, kernel: int, stride: int):
    """[..., H, W, C] -> [..., Ho, Wo, k * k * C], ordered (ky, kx, c) like a flax kernel."""
    h, w = x.shape[-3], x.shape[-2]
    ho, wo = conv_output_size(h, kernel, stride), conv_output_size(w, kernel, stride)
    cols = []
    for i in range(kernel):
        for j in range(kernel):
            cols.append(x[..., i : i + stride * (ho - 1) + 1 : stride, j : j + stride * (wo - 1) + 1 : stride, :])
    return jnp.concatenate(cols, axis=-1)


def conv2d(x, kernel_weights, stride: int):
    """VALID convolution of x [..., H, W, Cin] with weights [k, k, Cin, Cout]."""
    k, _, cin, cout = kernel_weights.shape
    return patches(x, k, stride) @ kernel_weights.reshape(k * k * cin, cout)


class Conv(nn.Module):
    """A bias-free VALID convolution through `conv2d` (the callers add their own bias)."""

    features: int
    kernel: int
    stride: int

    @nn.compact
    def __call__(self, x):
        w = self.param("kernel", relu_init, (self.kernel, self.kernel, x.shape[-1], self.features))
        return conv2d(x, w, self.stride)


def mlp(x, sizes, activation=nn.tanh, name_prefix="dense"):
    """Hidden Dense layers with `activation` (the PPO heads' tanh MLPs)."""
    for i, size in enumerate(sizes):
        x = activation(nn.Dense(size, kernel_init=relu_init, name=f"{name_prefix}_{i}")(x))
    return x
