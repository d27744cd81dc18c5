"""Event lists and dense event representations, all computed from `Crossings`.

Layouts are channels-last (flax convolutions are NHWC): a count volume is
[bins, H, W, 2] with channel 0 the positive (ON) and channel 1 the negative (OFF) events;
an event frame is [H, W, 2]; a voxel grid is [bins, H, W], polarity-signed.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from ceril_jax.events.timestamp import Timestamp

TONIC_DTYPE = np.dtype([("x", np.int16), ("y", np.int16), ("t", np.int64), ("p", bool)])


@struct.dataclass
class Crossings:
    """The events of intervals per pixel: [..., G, H, W], G the source groups (threshold
    crossings, then shot noise). Event j of a pixel is at fraction a + j b of its interval."""

    count: jax.Array  # float32 holding whole numbers (no conversions on the hot path)
    pol: jax.Array  # float32, +1 or -1
    a: jax.Array  # fractional time of the first event
    b: jax.Array  # fractional time between consecutive events

    def frac(self, j):
        """Fractional time of event j, clamped to the interval (only noise leaves it)."""
        return jnp.clip(self.a + j * self.b, 0.0, 1.0)


@struct.dataclass
class Events:
    """A fixed-capacity, time-sorted event list; unused slots have valid = False."""

    x: jax.Array  # [capacity] int32 column
    y: jax.Array  # [capacity] int32 row
    t: Timestamp  # [capacity]
    p: jax.Array  # [capacity] int32, +1 or -1
    valid: jax.Array  # [capacity] bool
    n_dropped: jax.Array  # int32: events that did not fit

    @property
    def n_valid(self):
        return jnp.sum(self.valid, axis=-1)

    def to_tonic(self) -> np.ndarray:
        """The valid events as tonic's structured array (x, y, t in microseconds, p True=ON)."""
        valid = np.asarray(self.valid)
        out = np.empty(int(valid.sum()), TONIC_DTYPE)
        out["x"], out["y"] = np.asarray(self.x)[valid], np.asarray(self.y)[valid]
        out["t"] = self.t.to_microseconds()[valid]
        out["p"] = np.asarray(self.p)[valid] > 0
        return out


def event_list(crossed: Crossings, t0: Timestamp, t1: Timestamp, capacity: int) -> Events:
    """Materialise the events of intervals [K] (crossings [K, G, H, W]) into `capacity` slots.

    Slots are filled interval by interval, so when the capacity is too small the events
    of the latest intervals are the ones dropped (and counted in `n_dropped`).
    """
    K, G, H, W = crossed.count.shape
    counts = crossed.count.reshape(-1).astype(jnp.int32)
    ends = jnp.cumsum(counts)
    total = ends[-1]
    slot = jnp.arange(capacity, dtype=jnp.int32)
    src = jnp.minimum(jnp.searchsorted(ends, slot, side="right"), counts.size - 1)
    j = slot - (ends[src] - counts[src])
    valid = slot < total
    k = src // (G * H * W)
    pixel = src % (H * W)
    frac = jnp.clip(crossed.a.reshape(-1)[src] + j * crossed.b.reshape(-1)[src], 0.0, 1.0)
    frac = jnp.where(valid, frac, 0.0)
    t = Timestamp(sec=t0.sec[k], frac=t0.frac[k]).add(frac * t1.minus(t0)[k])
    # Intervals are in time order, so (interval, fraction) orders events by time.
    order_k = jnp.where(valid, k, K)
    _, _, x, y, p, sec, tfrac, valid = jax.lax.sort(
        (order_k, frac, pixel % W, pixel // W, crossed.pol.reshape(-1)[src].astype(jnp.int32), t.sec, t.frac, valid),
        num_keys=2,
        is_stable=True,
    )
    return Events(
        x=x,
        y=y,
        t=Timestamp(sec=sec, frac=tfrac),
        p=jnp.where(valid, p, 0),
        valid=valid,
        n_dropped=jnp.maximum(total - capacity, 0).astype(jnp.int32),
    )


def count_volume(crossed: Crossings) -> jax.Array:
    """Events per interval, pixel and polarity: crossings [K, G, H, W] -> [K, H, W, 2]."""
    if crossed.count.shape[-3] == 1:  # one source: select, no reduction (2x faster on CPU)
        count, pos = crossed.count[..., 0, :, :], crossed.pol[..., 0, :, :] > 0
        return jnp.stack([jnp.where(pos, count, 0.0), jnp.where(pos, 0.0, count)], axis=-1)
    pos = jnp.sum(jnp.where(crossed.pol > 0, crossed.count, 0.0), axis=-3)
    neg = jnp.sum(jnp.where(crossed.pol < 0, crossed.count, 0.0), axis=-3)
    return jnp.stack([pos, neg], axis=-1)


def event_frame(volume, start: int = 0, stop: int | None = None) -> jax.Array:
    """Paper eq. 10: events accumulated per pixel and polarity over bins [start, stop)."""
    return jnp.sum(volume[..., start:stop, :, :, :], axis=-4)


def _ramp_sums(count, alpha, beta, lo, hi):
    """For events at alpha + j beta (j < count): how many, and the sum of their positions,
    lie in [lo, hi)."""
    moving = beta > 1e-12
    safe_beta = jnp.where(moving, beta, 1.0)
    j_lo = jnp.clip(jnp.ceil((lo - alpha) / safe_beta), 0, count)
    j_hi = jnp.clip(jnp.ceil((hi - alpha) / safe_beta), 0, count)
    n = j_hi - j_lo
    s = n * alpha + beta * (j_lo + j_hi - 1) * n / 2
    n0 = jnp.where((alpha >= lo) & (alpha < hi), count, 0).astype(jnp.float32)
    return jnp.where(moving, n, n0), jnp.where(moving, s, n0 * alpha)


def voxel_grid(crossed: Crossings, t0: Timestamp, t1: Timestamp, bins: int) -> jax.Array:
    """Polarity-signed voxel grid [bins, H, W] with bilinear time weights over the window
    t0[0] .. t1[-1], in closed form (sums of hat functions over arithmetic sequences)."""
    window = t1.minus(jax.tree.map(lambda x: x[0], t0))[-1]
    offset = t0.minus(jax.tree.map(lambda x: x[0], t0))  # [K]
    length = t1.minus(t0)
    scale = (bins - 1) / window
    expand = lambda v: v[:, None, None, None]
    alpha = scale * (expand(offset) + expand(length) * crossed.a)  # [K, G, H, W]
    beta = scale * expand(length) * crossed.b
    count, sign = crossed.count, crossed.pol
    grids = []
    for n in range(bins):
        n_left, s_left = _ramp_sums(count, alpha, beta, n - 1.0, float(n))
        n_right, s_right = _ramp_sums(count, alpha, beta, float(n), n + 1.0)
        weight = (s_left - (n - 1) * n_left) + ((n + 1) * n_right - s_right)
        grids.append(jnp.sum(sign * weight, axis=(0, 1)))
    return jnp.stack(grids)
