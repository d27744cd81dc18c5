"""An event-camera simulator with ESIM semantics, in closed form with fixed shapes.

Per pixel and per pair of frames (log intensities L0 -> L1) ESIM walks the threshold
levels `ref + k C` and emits one event at each level it crosses, its time linearly
interpolated between the frame times; the reference follows every crossing. Between two
frames the crossed levels form an arithmetic sequence, so here each pixel's crossings of
one interval are described by four numbers: a count, a polarity, the first event's
fractional time `a` in (0, 1] and the step `b` between consecutive events' fractional
times. The refractory period keeps every m-th crossing, also a closed form. Nothing is
looped per event: dense representations are computed from these numbers directly, and
the event list is materialised only on request, at a fixed capacity.

Noise models: a per-pixel threshold mismatch sampled once at `init` (v2e / Prophesee
style, `mismatch_sigma` relative to the threshold), per-frame Gaussian threshold noise
(ESIM style, `threshold_noise` in log units), leak events (the reference drifts down at
`leak_rate` thresholds per second, v2e style) and shot noise (`shot_noise_rate` events
per pixel per second, at most one per pixel and interval, random polarity, uniform time;
the reference does not move). With noise off the events are ESIM's exactly.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, fields

import jax
import jax.numpy as jnp
from flax import struct

from ceril_jax.events.representations import Crossings, Events, event_list
from ceril_jax.events.timestamp import Timestamp

MIN_THRESHOLD = 0.01  # ESIM's floor for noisy thresholds
NEVER = -(2**30)  # "no event yet" (whole seconds)
UNROLL_LIMIT = 16  # sequences of up to this many intervals are unrolled


@dataclass(frozen=True)
class EventConfig:
    threshold_pos: float = 0.2
    threshold_neg: float = 0.2
    log_eps: float = 1e-3
    refractory: float = 0.0  # seconds; an event closer than this to the pixel's last is dropped
    mismatch_sigma: float = 0.0  # relative std of per-pixel thresholds, sampled at init
    threshold_noise: float = 0.0  # std (log units) of per-frame threshold noise, ESIM style
    shot_noise_rate: float = 0.0  # events per pixel per second
    leak_rate: float = 0.0  # reference drift, thresholds per second

    def __post_init__(self):
        positive = ("threshold_pos", "threshold_neg", "log_eps")
        for f in fields(self):
            v = getattr(self, f.name)
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
                raise ValueError(f"EventConfig.{f.name}={v!r} is invalid: it must be a finite number")
            if f.name in positive and v <= 0:
                raise ValueError(f"EventConfig.{f.name}={v!r} is invalid: allowed values are > 0")
            if f.name not in positive and v < 0:
                raise ValueError(f"EventConfig.{f.name}={v!r} is invalid: allowed values are >= 0")

    @property
    def groups(self) -> int:
        """Event sources per pixel and interval: threshold crossings, plus shot noise."""
        return 2 if self.shot_noise_rate > 0 else 1


@struct.dataclass
class SimState:
    # [H, W] reference level minus the log intensity of the last frame: small numbers
    # that float32 keeps to ~1e-8, where the level itself (|L| up to 7) would lose 1e-6.
    offset: jax.Array
    c_pos: jax.Array  # [H, W] per-pixel thresholds (mismatch applied)
    c_neg: jax.Array
    last: Timestamp  # [H, W] time of each pixel's last event (kept only with a refractory period)
    key: jax.Array


def log_intensity(frame, config: EventConfig):
    return jnp.log(config.log_eps + jnp.asarray(frame, jnp.float32))


def init(frame0, config: EventConfig, key: jax.Array) -> SimState:
    """Reference levels from the first frame; thresholds with mismatch if configured."""
    shape = jnp.shape(frame0)
    key, k_pos, k_neg = jax.random.split(key, 3)
    c_pos = jnp.full(shape, config.threshold_pos, jnp.float32)
    c_neg = jnp.full(shape, config.threshold_neg, jnp.float32)
    if config.mismatch_sigma > 0:
        c_pos = jnp.maximum(MIN_THRESHOLD, c_pos * (1 + config.mismatch_sigma * jax.random.normal(k_pos, shape)))
        c_neg = jnp.maximum(MIN_THRESHOLD, c_neg * (1 + config.mismatch_sigma * jax.random.normal(k_neg, shape)))
    never = Timestamp(sec=jnp.full(shape, NEVER, jnp.int32), frac=jnp.zeros(shape, jnp.float32))
    return SimState(offset=jnp.zeros(shape, jnp.float32), c_pos=c_pos, c_neg=c_neg, last=never, key=key)


def reference_level(state: SimState, last_frame, config: EventConfig):
    """Each pixel's ESIM reference level, given the frame the state last saw."""
    return log_intensity(last_frame, config) + state.offset


def crossings(state: SimState, frame_prev, frame_cur, t0: Timestamp, t1: Timestamp, config: EventConfig):
    """One interval: the new state and the interval's `Crossings`."""
    L0, L1 = log_intensity(frame_prev, config), log_intensity(frame_cur, config)
    return _log_crossings(state, L0, L1, t0, t1, config)


def _shot_noise(key, shape, rate: float, dt) -> Crossings:
    """Shot noise over an interval `dt`: at most one event per pixel (a Poisson process of
    `rate` per second, fired with probability 1 - exp(-rate dt)), a random polarity, at
    a uniform time in the interval."""
    k_fire, k_pol, k_time = jax.random.split(key, 3)
    fire = jax.random.uniform(k_fire, shape) < 1.0 - jnp.exp(-rate * dt)
    return Crossings(
        count=fire.astype(jnp.float32)[None],
        pol=jnp.where(jax.random.bernoulli(k_pol, 0.5, shape), 1.0, -1.0)[None],
        a=jax.random.uniform(k_time, shape)[None],
        b=jnp.zeros((1,) + shape),
    )


def _log_crossings(state: SimState, L0, L1, t0: Timestamp, t1: Timestamp, config: EventConfig):
    # Everything is relative to L0: the reference is kept as its offset from L0. (log1p
    # of the intensity ratio would avoid the cancellation in L1 - L0, but it runs 4x
    # slower than log on XLA's CPU backend, and the float32 error of L1 - L0, 5e-7 at
    # worst, moves event times by well under a microsecond.)
    span = L1 - L0
    dt = t1.minus(t0)
    key = state.key
    if config.threshold_noise > 0 or config.shot_noise_rate > 0:  # static: no RNG work otherwise
        key, k_noise_p, k_noise_n, k_shot = jax.random.split(state.key, 4)
    uniform = config.mismatch_sigma == 0 and config.threshold_noise == 0
    # Uniform thresholds are compile-time constants: a multiply instead of a divide.
    c_pos, c_neg = (config.threshold_pos, config.threshold_neg) if uniform else (state.c_pos, state.c_neg)
    if config.threshold_noise > 0:
        c_pos = jnp.maximum(MIN_THRESHOLD, c_pos + config.threshold_noise * jax.random.normal(k_noise_p, L0.shape))
        c_neg = jnp.maximum(MIN_THRESHOLD, c_neg + config.threshold_noise * jax.random.normal(k_noise_n, L0.shape))
    # Leak: the reference drifts down by `leak` over the interval. Equivalently the
    # signal rises by `leak` against a fixed reference, so the crossings stay linear.
    leak = config.leak_rate * dt * c_pos if config.leak_rate > 0 else 0.0
    span = span + leak

    diff = span - state.offset  # L1 - reference
    rising = diff >= 0
    pol = jnp.where(rising, 1.0, -1.0)
    c = jnp.where(rising, c_pos, c_neg)
    inv_c = jnp.where(rising, 1.0 / c_pos, 1.0 / c_neg) if uniform else 1.0 / c
    n_cross = jnp.floor(jnp.abs(diff) * inv_c)  # integer-valued float32
    safe_span = jnp.where(span == 0, 1.0, span)  # only noise crosses without a change
    a1 = (state.offset + pol * c) / safe_span  # level k=1's interpolated fraction
    b1 = pol * c / safe_span

    if config.refractory > 0:
        # Crossing k (1-based) is at a1 + (k - 1) b1. Keep the first one at least
        # `refractory` after the pixel's last event, then every m-th (ESIM's `>=`).
        spacing = jnp.maximum(b1 * dt, 1e-12)
        since = state.last.minus(t0) + config.refractory  # earliest allowed, from t0
        k0 = jnp.maximum(1.0, jnp.ceil((since / jnp.maximum(dt, 1e-12) - a1) / jnp.maximum(b1, 1e-12)) + 1)
        m = jnp.maximum(1.0, jnp.ceil(config.refractory / spacing - 1e-6))
        count = jnp.where(n_cross >= k0, jnp.floor((n_cross - k0) / m) + 1, 0.0)
        a, b = a1 + (k0 - 1) * b1, m * b1
    else:
        count, a, b = n_cross, a1, b1

    offset = state.offset + pol * n_cross * c - span  # the new reference minus L1
    crossed = Crossings(count=count[None], pol=pol[None], a=a[None], b=b[None])
    if config.shot_noise_rate > 0:
        shot = _shot_noise(k_shot, L0.shape, config.shot_noise_rate, dt)
        crossed = jax.tree.map(lambda x, y: jnp.concatenate([x, y]), crossed, shot)

    last = state.last
    if config.refractory > 0:  # only the refractory period reads the last event's time
        last_frac = jnp.max(jnp.where(crossed.count > 0, crossed.frac(crossed.count - 1), -1.0), axis=0)
        fired = last_frac >= 0
        new_last = t0.add(jnp.maximum(last_frac, 0.0) * dt)
        last = jax.tree.map(lambda n, o: jnp.where(fired, n, o), new_last, state.last)
    return SimState(offset=offset, c_pos=state.c_pos, c_neg=state.c_neg, last=last, key=key), crossed


def scan_crossings(state: SimState, frames, times: Timestamp, config: EventConfig, keep_states: bool = False):
    """Crossings of every interval of frames [T, H, W] at times [T]: [T - 1, G, H, W]
    (with `keep_states`, also the state after each interval, [T - 1, ...])."""
    logs = log_intensity(frames, config)  # once per frame, not twice per interval

    def body(state, x):
        L0, L1, t0, t1 = x
        state, crossed = _log_crossings(state, L0, L1, t0, t1, config)
        return state, (crossed, state) if keep_states else crossed

    t0 = jax.tree.map(lambda x: x[:-1], times)
    t1 = jax.tree.map(lambda x: x[1:], times)
    intervals = frames.shape[0] - 1
    if intervals > UNROLL_LIMIT:
        state, out = jax.lax.scan(body, state, (logs[:-1], logs[1:], t0, t1))
    else:
        # A step's few intervals as straight-line code: XLA fuses them, and drops what
        # the caller does not read (event times, when only the count volume is used).
        outs = []
        for k in range(intervals):
            state, one = body(state, jax.tree.map(lambda x: x[k], (logs[:-1], logs[1:], t0, t1)))
            outs.append(one)
        out = jax.tree.map(lambda *xs: jnp.stack(xs), *outs)
    return (state, *out) if keep_states else (state, out)


def idle_intervals_are_identity(config: EventConfig) -> bool:
    """Whether an interval between two equal frames at one time leaves the state as it is
    and has no events: true without per-frame threshold noise and shot noise (which draw
    from the key in every interval); then the events of a step cut short after k intervals
    are the first k of the whole step's."""
    return config.threshold_noise == 0 and config.shot_noise_rate == 0


def max_count(config: EventConfig) -> int | None:
    """The most events one pixel can fire between two frames with intensities in [0, 1]
    (None where threshold noise, mismatch or leak leave it unbounded): the log intensity
    moves by at most R = log((1 + eps) / eps), the reference starts within one threshold C
    of it, so at most floor(R / C) + 1 crossings (one more for float32 rounding), and shot
    noise adds at most one."""
    if config.mismatch_sigma or config.threshold_noise or config.leak_rate:
        return None
    span = math.log((1.0 + config.log_eps) / config.log_eps)
    return math.floor(span / min(config.threshold_pos, config.threshold_neg)) + 2 + (config.shot_noise_rate > 0)


def step(state: SimState, frame_prev, frame_cur, t0: Timestamp, t1: Timestamp, config: EventConfig, capacity: int):
    """Streaming form: the events between two frames, as a fixed-capacity list.

    `frame_prev` is the previous call's `frame_cur` (or `init`'s frame)."""
    state, crossed = crossings(state, frame_prev, frame_cur, t0, t1, config)
    one = jax.tree.map(lambda x: x[None], (crossed, t0, t1))
    return state, event_list(*one, capacity)


def simulate(frames, times: Timestamp, config: EventConfig, key: jax.Array, capacity: int) -> Events:
    """Whole-sequence form: every event of frames [T, H, W] taken at `times` [T]."""
    state = init(frames[0], config, key)
    _, crossed = scan_crossings(state, frames, times, config)
    t0 = jax.tree.map(lambda x: x[:-1], times)
    t1 = jax.tree.map(lambda x: x[1:], times)
    return event_list(crossed, t0, t1, capacity)
