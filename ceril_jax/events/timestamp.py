"""Event timestamps that keep sub-microsecond resolution for years of simulated time.

float32 seconds from the start of a run lose microseconds after about 8 s (v2e's
defect); JAX has no int64 without x64 mode. A `Timestamp` is whole seconds (int32) plus
the fraction of the second (float32 in [0, 1), resolution about 6e-8 s).
"""

from __future__ import annotations

from fractions import Fraction

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct


@struct.dataclass
class Timestamp:
    sec: jax.Array  # int32 whole seconds
    frac: jax.Array  # float32 fraction of the second, in [0, 1)

    @staticmethod
    def from_seconds(seconds) -> Timestamp:
        """From host float64 seconds (exact to float64); use outside jitted code."""
        t = np.asarray(seconds, np.float64)
        sec = np.floor(t)
        return Timestamp(sec=jnp.asarray(sec, jnp.int32), frac=jnp.asarray(t - sec, jnp.float32))

    @staticmethod
    def from_count(count, period: float) -> Timestamp:
        """`count` (int32 array) periods of `period` seconds, exactly, inside jitted code.

        The period is taken as the nearest fraction p / q with q <= 10^6, so the whole
        seconds are integer arithmetic: count * p // q.
        """
        f = Fraction(period).limit_denominator(1_000_000)
        p, q = f.numerator, f.denominator
        count = jnp.asarray(count, jnp.int32)
        # count * p may overflow int32 for long runs: split count into quotient and rest.
        whole_per_q, rest = count // q, count % q
        sec = whole_per_q * p + (rest * p) // q
        frac = ((rest * p) % q).astype(jnp.float32) / q
        return Timestamp(sec=sec, frac=frac)

    def add(self, seconds) -> Timestamp:
        """Self plus a (small, float32) number of seconds, normalised."""
        s = self.frac + jnp.asarray(seconds, jnp.float32)
        carry = jnp.floor(s)
        return Timestamp(sec=self.sec + carry.astype(jnp.int32), frac=s - carry)

    def minus(self, other: Timestamp) -> jax.Array:
        """self - other in float32 seconds (precise when the difference is small)."""
        return (self.sec - other.sec).astype(jnp.float32) + (self.frac - other.frac)

    def to_microseconds(self) -> np.ndarray:
        """int64 microseconds on the host (tonic's `t` field)."""
        return np.asarray(self.sec, np.int64) * 1_000_000 + np.round(np.asarray(self.frac, np.float64) * 1e6).astype(
            np.int64
        )

    def to_seconds(self) -> np.ndarray:
        """float64 seconds on the host."""
        return np.asarray(self.sec, np.float64) + np.asarray(self.frac, np.float64)
