"""The paper's baselines: NatureCNN (on RGB frames or 2-channel event frames), an SNN of
leaky integrate-and-fire conv layers, and the physics-state reference."""

from __future__ import annotations

from collections.abc import Sequence

import flax.linen as nn
import jax
import jax.numpy as jnp

from ceril_jax.nets.edec import reset_carry, zero_carry
from ceril_jax.nets.layers import SPARSE_BLOCKS, Conv, relu_init, time_major_mask


class NatureCNN(nn.Module):
    """Mnih et al. 2015's layout: k8 s4, k4 s2, k3 s1 convolutions and a Dense layer, ReLU
    throughout. The defaults are the Nature sizes (32, 64, 64, Dense 512); the trainer
    builds it at `net.channels` / `net.features` (16, 32, 32, Dense 128 by default)."""

    channels: Sequence[int] = (32, 64, 64)
    kernels: Sequence[int] = (8, 4, 3)
    strides: Sequence[int] = (4, 2, 1)
    features: int = 512
    sparse_blocks: int = 0  # > 0 for event frames: the first convolution is block-sparse (see EDeNN)

    @nn.compact
    def __call__(self, x):
        """x [B, H, W, C] -> features [B, F]."""
        for i, (c, k, s) in enumerate(zip(self.channels, self.kernels, self.strides)):
            conv = Conv(c, k, s, sparse_blocks=self.sparse_blocks if i == 0 else 0, name=f"conv_{i}")
            x = nn.relu(conv(x) + self.param(f"bias_{i}", nn.initializers.zeros, (c,)))
        return nn.relu(nn.Dense(self.features, kernel_init=relu_init, name="dense")(x.reshape(x.shape[0], -1)))


@jax.custom_jvp
def spike(v):
    """Heaviside H(v) forward; SuperSpike surrogate 1 / (1 + beta |v|)^2 backward."""
    v = jnp.asarray(v)
    return (v > 0).astype(v.dtype)


SURROGATE_BETA = 10.0


@spike.defjvp
def _spike_jvp(primals, tangents):
    (v,), (dv,) = primals, tangents
    return spike(v), dv / (1.0 + SURROGATE_BETA * jnp.abs(v)) ** 2


def lif(current, v0, leak: float, threshold: float, valid=None):
    """Leaky integrate-and-fire over axis 1 of current [B, T, ...]; soft reset.

    v_t = leak * v_(t-1) + I_t, s_t = H(v_t - threshold), then v_t -= s_t * threshold.
    Returns spikes [B, T, ...], membrane potentials before reset [B, T, ...], and v_T.
    Invalid bins (`valid` [B, T] false) leave the neurons untouched and silent.
    """
    if valid is None:
        valid = jnp.ones(current.shape[:2], bool)
    mask = time_major_mask(valid, current.ndim)

    def body(v_prev, x):
        i_t, m_t = x
        v = leak * v_prev + i_t
        s = spike(v - threshold) * m_t
        return jnp.where(m_t, v - s * threshold, v_prev), (s, jnp.where(m_t, v, v_prev))

    v_last, (s, v) = jax.lax.scan(body, v0, (jnp.moveaxis(current, 1, 0), mask))
    return jnp.moveaxis(s, 0, 1), jnp.moveaxis(v, 0, 1), v_last


class SNN(nn.Module):
    """The CERiL authors' three-layer adaptation of Gehrig et al. 2020: LIF conv layers
    (their sizes 32 k8 s4, 64 k4 s2, 128 k3 s1 are the defaults; the trainer builds it at
    `net.channels`, 16/32/32 by default) run over the bins, the last layer's membrane
    potential at the last bin mean-pooled over space as the features. Each layer's
    convolution runs over all bins at once; only the neuron dynamics are scanned."""

    channels: Sequence[int] = (32, 64, 128)
    kernels: Sequence[int] = (8, 4, 3)
    strides: Sequence[int] = (4, 2, 1)
    leak: float = 0.9
    threshold: float = 1.0
    sparse_blocks: int = SPARSE_BLOCKS  # the first convolution reads events: block-sparse (see EDeNN)

    @nn.compact
    def __call__(self, x, carry, reset, valid=None, return_spikes: bool = False):
        carry = reset_carry(carry, reset)
        h, new_carry, spikes = x, [], []
        for i, (c, k, s) in enumerate(zip(self.channels, self.kernels, self.strides)):
            current = Conv(c, k, s, sparse_blocks=self.sparse_blocks if i == 0 else 0, name=f"conv_{i}")(h)
            h, v, v_last = lif(current, carry[i], self.leak, self.threshold, valid)
            new_carry.append(v_last)
            spikes.append(h)
        features = jnp.mean(v[:, -1], axis=(1, 2))
        if return_spikes:
            return features, tuple(new_carry), spikes
        return features, tuple(new_carry)

    def initial_carry(self, batch: int, height: int, width: int):
        return zero_carry(batch, height, width, self.channels, self.kernels, self.strides)
