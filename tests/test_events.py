"""The event simulator against a plain-loop NumPy transcription of ESIM's algorithm."""

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from ceril_jax import events as ev
from ceril_jax import sim

CAPACITY = 16384


def esim_reference(frames, times, c_pos=0.2, c_neg=0.2, eps=1e-3, refractory=0.0):
    """ESIM's per-pixel loop (event_simulator.cpp), in float64 Python.

    Returns the events as a list of (x, y, t, p) and the reference levels after each frame.
    """
    L = np.log(eps + np.asarray(frames, np.float64))
    ref = L[0].copy()
    last = np.full(ref.shape, -np.inf)
    out, refs = [], [ref.copy()]
    for i in range(1, len(L)):
        t0, t1 = times[i - 1], times[i]
        for y in range(L.shape[1]):
            for x in range(L.shape[2]):
                it, itdt = L[i - 1, y, x], L[i, y, x]
                if abs(itdt - it) <= 1e-9:
                    continue
                pol = 1 if itdt >= it else -1
                c = c_pos if pol > 0 else c_neg
                cross = ref[y, x]
                while True:
                    cross += pol * c
                    if (pol > 0 and it < cross <= itdt) or (pol < 0 and itdt <= cross < it):
                        t = t0 + (cross - it) / (itdt - it) * (t1 - t0)
                        if t - last[y, x] >= refractory:
                            out.append((x, y, t, pol))
                            last[y, x] = t
                        ref[y, x] = cross
                    else:
                        break
        refs.append(ref.copy())
    return out, np.array(refs)


def smooth_frames(seed, T=24, H=12, W=14):
    """Random smooth brightness: a few drifting sinusoids, in [0.02, 0.98]."""
    rng = np.random.default_rng(seed)
    y, x = np.mgrid[:H, :W]
    out = np.zeros((T, H, W))
    for _ in range(3):
        kx, ky, w, ph = rng.uniform(0.1, 0.6), rng.uniform(0.1, 0.6), rng.uniform(0.2, 1.2), rng.uniform(0, 6)
        out += np.sin(kx * x[None] + ky * y[None] + w * np.arange(T)[:, None, None] + ph)
    return (0.5 + 0.16 * out).clip(0.02, 0.98).astype(np.float32)


def rendered_frames(steps=10):
    env = sim.make("cartpole", substeps=4, resolution=(16, 24), crop=(0.25, 0.75, 0.15, 0.75))
    state = env.reset_to(jnp.array([0.0, 0.5, 0.05, -0.8]))
    frames, times = [np.asarray(state.obs[-1])], [0.0]
    for k in range(steps):
        state = env.step(state, k % 2)
        frames += list(np.asarray(state.obs))
        times += list(np.asarray(state.info["frame_substep"]) * env.substep_dt)
    return np.array(frames), np.array(times, np.float64)


_simulate = jax.jit(ev.simulate, static_argnames=("config", "capacity"))


def run(frames, times, capacity=CAPACITY, **config):
    return _simulate(
        jnp.asarray(frames),
        ev.Timestamp.from_seconds(times),
        config=ev.EventConfig(**config),
        key=jax.random.PRNGKey(0),
        capacity=capacity,
    )


def per_pixel(events_xytp, shape):
    """{(x, y, p): sorted times} from (x, y, t, p) rows."""
    table = {}
    for x, y, t, p in events_xytp:
        table.setdefault((int(x), int(y), int(p)), []).append(float(t))
    return {k: np.sort(v) for k, v in table.items()}


def ours_as_rows(e: ev.Events):
    v = np.asarray(e.valid)
    return list(zip(np.asarray(e.x)[v], np.asarray(e.y)[v], e.t.to_seconds()[v], np.asarray(e.p)[v]))


def assert_same_events(ours, ref, t_atol=1e-6):
    a, b = per_pixel(ours, None), per_pixel(ref, None)
    assert a.keys() == b.keys()
    for k in a:
        assert len(a[k]) == len(b[k]), k  # identical counts per pixel and polarity
        np.testing.assert_allclose(a[k], b[k], atol=t_atol, rtol=0)


@pytest.mark.parametrize("seed", [0, 1])
def test_matches_esim_loop_on_smooth_frames(seed):
    frames = smooth_frames(seed)
    # Far from t = 0: float32 seconds would have lost the microseconds by now.
    times = 3600.0 + np.cumsum(np.random.default_rng(seed).uniform(0.002, 0.02, len(frames)))
    ref_events, _ = esim_reference(frames, times)
    events = run(frames, times)
    assert int(events.n_dropped) == 0 and len(ref_events) > 200
    assert_same_events(ours_as_rows(events), ref_events)
    # Time-sorted.
    assert np.all(np.diff(events.t.to_seconds()[np.asarray(events.valid)]) >= 0)


def test_matches_esim_loop_on_rendered_frames():
    frames, times = rendered_frames()
    ref_events, _ = esim_reference(frames, times)
    events = run(frames, times)
    assert len(ref_events) > 50
    assert_same_events(ours_as_rows(events), ref_events)


def test_reconstruction_stays_within_one_threshold():
    """ESIM's own test: first frame plus or minus C per event tracks log intensity."""
    frames = smooth_frames(3)
    times = np.arange(len(frames)) * 0.01
    c = 0.2
    events = run(frames, times)
    valid = np.asarray(events.valid)
    t, x, y, p = (
        events.t.to_seconds()[valid],
        np.asarray(events.x)[valid],
        np.asarray(events.y)[valid],
        np.asarray(events.p)[valid],
    )
    L = np.log(1e-3 + frames.astype(np.float64))
    for i in range(len(frames)):
        rebuilt = L[0].copy()
        done = t <= times[i] + 1e-9
        np.add.at(rebuilt, (y[done], x[done]), c * p[done])
        assert np.all(np.abs(rebuilt - L[i]) <= c + 1e-5), i


def test_static_scene_gives_no_events():
    frames = np.repeat(smooth_frames(4)[:1], 10, axis=0)
    events = run(frames, np.arange(10) * 0.01)
    assert int(events.n_valid) == 0 and int(events.n_dropped) == 0


def test_polarity_flips_when_sequence_is_reversed():
    ramp = (
        np.linspace(0.05, 0.95, 12, dtype=np.float32)[:, None, None]
        * np.linspace(0.5, 1.0, 8, dtype=np.float32)[None, None, :]
    )
    frames = np.broadcast_to(ramp, (12, 3, 8)).copy()
    times = np.arange(12) * 0.01
    fwd, bwd = run(frames, times), run(frames[::-1].copy(), times)
    pf, pb = np.asarray(fwd.p)[np.asarray(fwd.valid)], np.asarray(bwd.p)[np.asarray(bwd.valid)]
    assert len(pf) > 0 and np.all(pf == 1) and np.all(pb == -1)
    vol_f = np.asarray(ev.count_volume(_crossings(frames, times)))
    vol_b = np.asarray(ev.count_volume(_crossings(frames[::-1].copy(), times)))
    np.testing.assert_array_equal(vol_f[..., 0].sum(0), vol_b[..., 1].sum(0))


def test_refractory_period_matches_esim_and_reference_still_moves():
    frames = smooth_frames(5, T=10)
    frames = np.where(np.arange(10)[:, None, None] % 2 == 0, frames, frames * 0.3)  # big jumps
    times = np.arange(10) * 0.01
    for t_ref in (0.002, 0.0037):
        ref_events, ref_levels = esim_reference(frames, times, refractory=t_ref)
        events = run(frames, times, refractory=t_ref)
        assert_same_events(ours_as_rows(events), ref_events)
        free = run(frames, times)
        assert int(events.n_valid) < int(free.n_valid)  # some were dropped
    state = jax.jit(
        lambda f: ev.scan_crossings(
            ev.init(f[0], ev.EventConfig(refractory=0.003), jax.random.PRNGKey(0)),
            f,
            ev.Timestamp.from_seconds(times),
            ev.EventConfig(refractory=0.003),
        )[0]
    )(jnp.asarray(frames))
    np.testing.assert_allclose(ev.reference_level(state, frames[-1], ev.EventConfig()), ref_levels[-1], atol=1e-5)


def test_overflow_is_counted_exactly():
    frames = smooth_frames(6)
    times = np.arange(len(frames)) * 0.01
    total = int(run(frames, times).n_valid)
    small = run(frames, times, capacity=100)
    assert int(small.n_valid) == 100 and int(small.n_dropped) == total - 100
    # The kept ones are events of the earliest intervals.
    assert small.t.to_seconds()[np.asarray(small.valid)].max() <= times[3]


def _crossings(frames, times, config=ev.EventConfig()):
    ts = ev.Timestamp.from_seconds(times)
    state = ev.init(jnp.asarray(frames[0]), config, jax.random.PRNGKey(0))
    return ev.scan_crossings(state, jnp.asarray(frames), ts, config)[1]


def test_streaming_and_whole_sequence_agree():
    frames = smooth_frames(7)
    times = 12.5 + np.arange(len(frames)) * 0.004
    config = ev.EventConfig()
    whole = run(frames, times)
    step = jax.jit(ev.step, static_argnames=("config", "capacity"))
    state = ev.init(jnp.asarray(frames[0]), config, jax.random.PRNGKey(0))
    ts = ev.Timestamp.from_seconds(times)
    rows = []
    for i in range(1, len(frames)):
        t0, t1 = jax.tree.map(lambda v: v[i - 1], ts), jax.tree.map(lambda v: v[i], ts)
        state, e = step(state, jnp.asarray(frames[i - 1]), jnp.asarray(frames[i]), t0, t1, config=config, capacity=512)
        assert int(e.n_dropped) == 0
        rows += ours_as_rows(e)
    streamed = np.array([(x, y, p) for x, y, t, p in rows]), np.array([t for *_, t, _ in rows])
    w = np.asarray(whole.valid)
    np.testing.assert_array_equal(
        streamed[0], np.stack([np.asarray(whole.x)[w], np.asarray(whole.y)[w], np.asarray(whole.p)[w]], 1)
    )
    np.testing.assert_allclose(streamed[1], whole.t.to_seconds()[w], atol=1e-9)


def test_dense_representations_equal_histograms_of_the_list():
    frames = smooth_frames(8, T=9)
    times = np.arange(9) * 0.01 + 100.0
    crossed = _crossings(frames, times)
    volume = np.asarray(ev.count_volume(crossed))
    events = run(frames, times)
    v = np.asarray(events.valid)
    x, y, p, t = np.asarray(events.x)[v], np.asarray(events.y)[v], np.asarray(events.p)[v], events.t.to_seconds()[v]
    K, (H, W) = len(frames) - 1, frames.shape[1:]
    interval = np.clip(np.searchsorted(times, t, side="left") - 1, 0, K - 1)
    hist = np.zeros((K, H, W, 2))
    np.add.at(hist, (interval, y, x, (p < 0).astype(int)), 1)
    assert volume.shape == (K, H, W, 2)
    np.testing.assert_array_equal(volume, hist)
    np.testing.assert_array_equal(ev.event_frame(volume, 2, 6), hist[2:6].sum(0))
    # Voxel grid: bilinear weights in normalised time over the whole window.
    bins = 5
    ts = ev.Timestamp.from_seconds(times)
    grid = np.asarray(
        ev.voxel_grid(crossed, jax.tree.map(lambda a: a[:-1], ts), jax.tree.map(lambda a: a[1:], ts), bins)
    )
    tau = (bins - 1) * (t - times[0]) / (times[-1] - times[0])
    ref = np.zeros((bins, H, W))
    for b in range(bins):
        np.add.at(ref[b], (y, x), p * np.maximum(0, 1 - np.abs(tau - b)))
    np.testing.assert_allclose(grid, ref, atol=2e-4)


def test_simulator_vmaps_over_environments():
    frames = np.stack([smooth_frames(9), smooth_frames(10)])
    times = np.arange(frames.shape[1]) * 0.01
    config = ev.EventConfig()
    batched = jax.jit(
        jax.vmap(
            lambda f, k: ev.simulate(f, ev.Timestamp.from_count(jnp.arange(f.shape[0]), 0.01), config, k, CAPACITY)
        )
    )(jnp.asarray(frames), jax.random.split(jax.random.PRNGKey(0), 2))
    for i in range(2):
        single = run(frames[i], times)
        np.testing.assert_array_equal(np.asarray(batched.x[i]), np.asarray(single.x))
        np.testing.assert_allclose(
            ev.Timestamp(batched.t.sec[i], batched.t.frac[i]).to_seconds(), single.t.to_seconds(), atol=1e-7
        )


def test_timestamps_keep_microseconds_after_an_hour():
    period = 0.02 / 3  # not a whole number of microseconds
    count = jnp.array([0, 1, 540_000, 540_001])  # 540k periods = one hour
    t = ev.Timestamp.from_count(count, period)
    expected_us = np.array([0, 1, 540_000, 540_001]) * period * 1e6
    np.testing.assert_allclose(t.to_seconds() * 1e6, expected_us, atol=0.1)
    later = t.add(jnp.float32(1.5e-6))
    np.testing.assert_allclose((later.to_seconds() - t.to_seconds()) * 1e6, 1.5, atol=0.05)


def test_noise_models():
    H, W, T, dt = 16, 16, 21, 0.01
    static = np.full((T, H, W), 0.5, np.float32)
    times = np.arange(T) * dt
    shot = run(static, times, shot_noise_rate=5.0)
    expected = H * W * (T - 1) * (1 - math.exp(-5.0 * dt))
    assert abs(int(shot.n_valid) - expected) < 4 * math.sqrt(expected)
    leak = run(static, times, leak_rate=12.0)  # 12 thresholds/s for 0.2 s: 2 ON events per pixel
    assert np.all(np.asarray(leak.p)[np.asarray(leak.valid)] == 1) and int(leak.n_valid) == 2 * H * W
    config = ev.EventConfig(mismatch_sigma=0.2)
    state = ev.init(jnp.asarray(static[0]), config, jax.random.PRNGKey(0))
    assert 0.02 < float(jnp.std(state.c_pos)) / 0.2 < 0.3 and float(jnp.min(state.c_pos)) >= 0.01
    noisy = run(smooth_frames(11), np.arange(24) * dt, threshold_noise=0.03)
    clean = run(smooth_frames(11), np.arange(24) * dt)
    assert int(noisy.n_valid) != int(clean.n_valid)


@pytest.mark.parametrize(
    "field,value",
    [
        ("threshold_pos", 0.0),
        ("threshold_neg", -0.1),
        ("refractory", -1e-3),
        ("mismatch_sigma", float("nan")),
        ("log_eps", 0.0),
        ("leak_rate", -1.0),
    ],
)
def test_config_validation_names_the_field(field, value):
    with pytest.raises(ValueError, match=field):
        ev.EventConfig(**{field: value})


def test_event_env_wrapper_matches_esim_over_an_episode():
    base = sim.make("cartpole", substeps=4, resolution=(16, 24), crop=(0.25, 0.75, 0.15, 0.75))
    env = ev.wrap(base, ev.EventConfig(threshold_pos=0.1, threshold_neg=0.1), capacity=1024, keep_frames=True)
    keys = jax.random.split(jax.random.PRNGKey(2), 3)
    state = jax.vmap(env.reset)(keys)  # vmapped over environments
    step = jax.jit(jax.vmap(env.step))
    frames = [np.asarray(state.pipeline_state.frame)]
    times, rows, volumes, physics = [np.zeros(3)], [], [], []
    for _ in range(8):
        state = step(state, jnp.full((3,), 1))  # accelerate: the cart moves several pixels
        assert state.obs.shape == (3, 4, 16, 24, 2)
        frames.append(np.asarray(state.info["frames"]).swapaxes(0, 1))
        times.append(np.asarray(state.info["frame_substep"]).T * base.substep_dt)
        rows.append(state.info["events"])
        volumes.append(np.asarray(state.obs))
        physics.append(np.asarray(state.info["physics"]))
    assert int(np.sum([np.asarray(r.n_dropped) for r in rows])) == 0
    np.testing.assert_allclose(physics[-1], np.asarray(state.pipeline_state.env.q), atol=0)
    for e in range(3):
        seq = np.concatenate([frames[0][e][None]] + [f[:, e] for f in frames[1:]])
        ts = np.concatenate([times[0][e : e + 1]] + [t[:, e] for t in times[1:]])
        ref_events, _ = esim_reference(seq, ts, c_pos=0.1, c_neg=0.1)
        ours = []
        for r in rows:
            one = jax.tree.map(lambda a: a[e], r)
            ours += ours_as_rows(one)
        assert len(ref_events) > 10
        assert_same_events(ours, ref_events)
        assert sum(v[e].sum() for v in volumes) == len(ref_events)


def test_event_env_resets_the_simulator_with_the_env():
    env = ev.wrap(sim.make("pendulum", substeps=2, resolution=16))
    state = env.reset(jax.random.PRNGKey(0))
    np.testing.assert_array_equal(state.pipeline_state.sim.offset, 0.0)
    assert float(state.obs.sum()) == 0.0 and state.obs.shape == (2, 16, 16, 2)
    with pytest.raises(ValueError, match="grey pixel"):
        ev.wrap(sim.make("pendulum", obs="state"))


@pytest.mark.parametrize("c_pos,c_neg", [(0.2, 0.2), (0.1, 0.15), (0.05, 0.3)])
def test_max_count_bounds_the_events_of_the_widest_swings(c_pos, c_neg):
    """Frames that swing between black and white (and partway back) fire the most events
    a pixel can: ESIM's own loop never counts more in an interval than `max_count`, which
    is tight, and the simulator's counts stay within it (what lets the trainer keep event
    counts as bytes)."""
    rng = np.random.default_rng(0)
    frames = np.stack([np.zeros((3, 4)), np.ones((3, 4)), rng.uniform(0, 1, (3, 4)), np.zeros((3, 4)), np.ones((3, 4))])
    frames = frames.astype(np.float32)
    times = np.arange(len(frames)) * 0.01
    config = ev.EventConfig(threshold_pos=c_pos, threshold_neg=c_neg)
    bound = ev.max_count(config)
    events, _ = esim_reference(frames, times, c_pos, c_neg)
    per_interval = np.zeros((len(frames) - 1, 3, 4), int)
    for x, y, t, _ in events:
        per_interval[min(int(np.ceil(t / 0.01 - 1e-9)) - 1, len(frames) - 2), y, x] += 1
    assert bound - 3 <= per_interval.max() <= bound
    assert float(jnp.max(_crossings(frames, times, config).count)) <= bound
    assert ev.max_count(ev.EventConfig(threshold_noise=0.05)) is None  # noisy thresholds: unbounded


@pytest.mark.parametrize(
    "config", [ev.EventConfig(threshold_pos=0.1, threshold_neg=0.1), ev.EventConfig(threshold_noise=0.02)]
)
def test_one_step_trigger_decides_at_the_first_sub_step_with_enough_events(config):
    """`EventEnv.step_triggered` against a NumPy loop over the whole step's per-sub-step
    event counts (the first sub-step whose running sum reaches the threshold, clipped to
    [min, max]), and its state against `step(num_substeps=k)` with that k; noise-free
    (the whole step's events cut) and with threshold noise (computed anew)."""
    env = ev.wrap(sim.make("cartpole", substeps=5, resolution=(24, 32)), config)
    keys = jax.random.split(jax.random.PRNGKey(4), 6)
    states = jax.vmap(env.reset)(keys)
    push = jax.jit(jax.vmap(lambda s: env.step(s, 1)))
    for _ in range(3):  # moving poles: events in every sub-step, some more than others
        states = push(states)
    actions = jnp.array([0, 1, 0, 1, 0, 1])
    whole = jax.vmap(env.step)(states, actions)
    per_substep = np.asarray(whole.info["substep_events"])
    assert per_substep.sum() > 0
    lo, hi = 2, 4
    # One program for all thresholds (the count is traced).
    trigger = jax.jit(jax.vmap(lambda s, a, m: env.step_triggered(s, a, m, lo, hi), in_axes=(0, 0, None)))
    cut_step = jax.jit(jax.vmap(lambda s, a, m: env.step(s, a, num_substeps=m)))
    for threshold in (1, int(np.median(per_substep.sum(axis=1)) // 2) + 1, 10**6):
        expected = []
        for counts in per_substep:
            total, k = 0, hi
            for j, c in enumerate(counts):
                total += c
                if total >= threshold:
                    k = j + 1
                    break
            expected.append(min(max(k, lo), hi))
        triggered, k = trigger(states, actions, jnp.int32(threshold))
        np.testing.assert_array_equal(np.asarray(k), expected)
        cut = cut_step(states, actions, jnp.asarray(expected))
        np.testing.assert_array_equal(np.asarray(triggered.obs), np.asarray(cut.obs))
        for name in ("frame_valid", "substep", "terminated", "substep_events", "n_events"):
            np.testing.assert_array_equal(np.asarray(triggered.info[name]), np.asarray(cut.info[name]), err_msg=name)
        for a, b in zip(jax.tree.leaves(triggered.pipeline_state), jax.tree.leaves(cut.pipeline_state)):
            np.testing.assert_allclose(np.asarray(a), np.asarray(b), atol=1e-6)
        np.testing.assert_allclose(np.asarray(triggered.reward), np.asarray(cut.reward), atol=1e-6)
