"""EDeC/EDeNN against NumPy loops, the heads' gradient routing, the SNN and the registry."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from ceril_jax import nets
from ceril_jax.nets import layers
from ceril_jax.nets.layers import block_sparse_conv2d, conv2d


def numpy_conv(x, w, stride):
    """Plain-loop VALID convolution: x [H, W, C], w [k, k, C, F]."""
    k, _, _, f = w.shape
    ho, wo = (x.shape[0] - k) // stride + 1, (x.shape[1] - k) // stride + 1
    out = np.zeros((ho, wo, f))
    for i in range(ho):
        for j in range(wo):
            patch = x[i * stride : i * stride + k, j * stride : j * stride + k]
            out[i, j] = np.einsum("abc,abcf->f", patch, w)
    return out


def numpy_edec(x, w, decay, bias, h0, stride):
    """x [T, H, W, C]: y_t = conv(x_t) + d y_(t-1), out = y + bias."""
    h, outs = h0, []
    for t in range(x.shape[0]):
        h = numpy_conv(x[t], w, stride) + decay * h
        outs.append(h + bias)
    return np.array(outs), h


def test_conv2d_matches_lax_conv_and_numpy():
    x = jax.random.normal(jax.random.PRNGKey(0), (2, 21, 17, 3))
    w = jax.random.normal(jax.random.PRNGKey(1), (4, 4, 3, 5))
    ours = conv2d(x, w, 2)
    ref = jax.lax.conv_general_dilated(x, w, (2, 2), "VALID", dimension_numbers=("NHWC", "HWIO", "NHWC"))
    np.testing.assert_allclose(ours, ref, atol=1e-4)
    np.testing.assert_allclose(ours[1], numpy_conv(np.asarray(x[1]), np.asarray(w), 2), atol=1e-4)


@pytest.fixture(scope="module")
def edec():
    layer = nets.EDeC(features=4, kernel=3, stride=2)
    x = jax.random.uniform(jax.random.PRNGKey(0), (2, 6, 9, 9, 2))
    params = layer.init(jax.random.PRNGKey(1), x, jnp.zeros((2, 4, 4, 4)))
    return layer, params, x


@pytest.mark.parametrize("recurrence", ["unroll", "associative", "scan"])
def test_edec_matches_numpy_loop(edec, recurrence):
    layer, params, x = edec
    layer = layer.clone(recurrence=recurrence)
    h0 = jax.random.normal(jax.random.PRNGKey(2), (2, 4, 4, 4))
    out, carry = layer.apply(params, x, h0)
    p = jax.tree.map(np.asarray, params["params"])
    d = p["decay"] / (1 + np.abs(p["decay"]))
    for b in range(2):
        ref_out, ref_carry = numpy_edec(np.asarray(x[b]), p["conv"]["kernel"], d, p["bias"], np.asarray(h0[b]), 2)
        np.testing.assert_allclose(out[b], ref_out, atol=1e-5)
        np.testing.assert_allclose(carry[b], ref_carry, atol=1e-5)


def test_edec_streaming_equals_whole_sequence_across_decisions(edec):
    layer, params, x = edec
    whole, _ = layer.apply(params, x, jnp.zeros((2, 4, 4, 4)))
    # Split the 6 bins into decisions of 2, 1 and 3 bins, passing the carry on.
    carry, pieces = jnp.zeros((2, 4, 4, 4)), []
    for lo, hi in ((0, 2), (2, 3), (3, 6)):
        out, carry = layer.apply(params, x[:, lo:hi], carry)
        pieces.append(out)
    np.testing.assert_allclose(jnp.concatenate(pieces, 1), whole, atol=1e-5)
    # Bin by bin with `step`.
    carry, steps = jnp.zeros((2, 4, 4, 4)), []
    for t in range(6):
        out, carry = layer.apply(params, x[:, t], carry, method="step")
        steps.append(out)
    np.testing.assert_allclose(jnp.stack(steps, 1), whole, atol=1e-5)


def test_edec_is_causal_and_decay_in_range(edec):
    layer, params, x = edec
    out, _ = layer.apply(params, x, jnp.zeros((2, 4, 4, 4)))
    bumped, _ = layer.apply(params, x.at[:, 3].add(5.0), jnp.zeros((2, 4, 4, 4)))
    np.testing.assert_array_equal(out[:, :3], bumped[:, :3])
    assert np.abs(np.asarray(bumped[:, 3:] - out[:, 3:])).max() > 1e-3
    big = jax.tree.map(lambda a: a, params)
    big["params"]["decay"] = jnp.array([-1e6, -3.0, 3.0, 1e6])
    d = layer.apply(big, method=lambda m: m.decay())
    assert np.all(np.abs(np.asarray(d)) < 1) and np.all(
        np.abs(np.asarray(layer.apply(params, method=lambda m: m.decay()))) < 1
    )


def test_edec_gradients_reach_decay_and_kernels(edec):
    layer, params, x = edec
    grads = jax.grad(lambda p: jnp.sum(layer.apply(p, x, jnp.ones((2, 4, 4, 4)))[0] ** 2))(params)["params"]
    for g in (grads["decay"], grads["conv"]["kernel"], grads["bias"]):
        assert np.all(np.isfinite(g)) and np.abs(np.asarray(g)).max() > 0


def test_partial_convolution_renormalises_valid_taps():
    layer = nets.EDeC(features=1, kernel=2, stride=2, partial=True)
    x = jnp.zeros((1, 1, 4, 4, 1)).at[0, 0, 0, 0, 0].set(1.0)  # one valid tap of four
    params = layer.init(jax.random.PRNGKey(0), x, jnp.zeros((1, 2, 2, 1)))
    params["params"]["conv"]["kernel"] = jnp.ones((2, 2, 1, 1))
    out, _ = layer.apply(params, x, jnp.zeros((1, 2, 2, 1)))
    np.testing.assert_allclose(np.asarray(out)[0, 0, :, :, 0], [[4.0, 0.0], [0.0, 0.0]])


def small_ceril(**options):
    """A two-layer `ceril` on 3 bins of 20 x 20 x 2 events (CartPole's 2 actions, 4 state components)."""
    small = dict(channels=(4, 8), kernels=(4, 3), strides=(2, 1), features=16)
    return nets.make_model(
        "ceril", obs_shape=(3, 20, 20, 2), action_size=2, discrete=True, state_size=4, **{**small, **options}
    )


@pytest.fixture(scope="module")
def ceril_small():
    spec = small_ceril()
    return spec, spec.init(jax.random.PRNGKey(0), 3)


def test_reset_mask_zeroes_exactly_the_named_envs(ceril_small):
    spec, params = ceril_small
    carry = jax.tree.map(lambda c: c + 1.0, spec.initial_carry(3))
    obs = jnp.zeros((3,) + spec.obs_shape)  # no input: the new carry is the decayed old one
    reset = jnp.array([False, True, False])
    out = spec.module.apply(params, obs, carry, reset)
    for c in out.carry:
        assert np.all(np.asarray(c[1]) == 0)
        assert np.all(np.abs(np.asarray(c)[[0, 2]]) > 0)


def test_detach_encoder_routes_gradients(ceril_small):
    spec, params = ceril_small
    obs = jax.random.uniform(jax.random.PRNGKey(1), (3,) + spec.obs_shape)
    carry, reset = spec.initial_carry(3), jnp.zeros(3, bool)

    def loss(p, which):
        out = spec.module.apply(p, obs, carry, reset)
        return {
            "actor": out.policy.log_prob(jnp.array([0, 1, 0])).sum(),
            "critic": jnp.sum(out.value**2),
            "projection": jnp.abs(out.projection - 1.0).sum(),
        }[which]

    norm = lambda g: float(sum(jnp.abs(x).sum() for x in jax.tree.leaves(g["params"]["encoder"])))
    grad = jax.jit(jax.grad(loss), static_argnums=1)  # compiled, not op by op
    for which in ("actor", "critic"):
        g = grad(params, which)
        assert norm(g) == 0.0
        assert float(sum(jnp.abs(x).sum() for x in jax.tree.leaves(g["params"]["heads"]))) > 0
    assert norm(grad(params, "projection")) > 0
    attached = spec.module.clone(detach_encoder=False)
    g = jax.jit(jax.grad(lambda p: attached.apply(p, obs, carry, reset).value.sum()))(params)
    assert norm(g) > 0


def test_snn_spikes_are_binary_with_surrogate_gradients():
    snn = nets.SNN(channels=(4, 8), kernels=(4, 3), strides=(2, 1), threshold=0.5)
    x = 3.0 * jax.random.uniform(jax.random.PRNGKey(0), (2, 4, 20, 20, 2))
    carry = snn.initial_carry(2, 20, 20)
    params = snn.init(jax.random.PRNGKey(1), x, carry, jnp.zeros(2, bool))
    feats, new_carry, spikes = snn.apply(params, x, carry, jnp.zeros(2, bool), return_spikes=True)
    for s in spikes:
        values = np.unique(np.asarray(s))
        assert set(values.tolist()) <= {0.0, 1.0}
    assert np.asarray(spikes[0]).mean() > 0.01  # it does spike
    g = jax.jit(jax.grad(lambda p: snn.apply(p, x, carry, jnp.zeros(2, bool))[0].sum()))(params)["params"]
    # conv_0 reaches the features only through layer-1 spikes: the surrogate carries it.
    assert np.all(np.isfinite(g["conv_0"]["kernel"])) and np.abs(np.asarray(g["conv_0"]["kernel"])).max() > 0
    np.testing.assert_allclose(jax.grad(lambda v: nets.spike(v))(jnp.float32(0.1)), 1 / (1 + 10 * 0.1) ** 2, rtol=1e-6)


def numpy_lif(current, v0, leak, threshold, valid):
    """Leaky integrate-and-fire, soft reset, bin by bin; an invalid bin changes nothing."""
    v_prev, spikes, potentials = v0.copy(), [], []
    for t in range(current.shape[1]):
        v = leak * v_prev + current[:, t]
        s = (v > threshold).astype(np.float64)
        m = valid[:, t].reshape((-1,) + (1,) * (current.ndim - 2))
        s = np.where(m, s, 0.0)
        potentials.append(np.where(m, v, v_prev))  # an invalid bin shows the held potential
        v_prev = np.where(m, v - s * threshold, v_prev)
        spikes.append(s)
    return np.stack(spikes, 1), np.stack(potentials, 1), v_prev


def test_lif_matches_numpy_loop():
    from ceril_jax.nets.baselines import lif

    rng = np.random.default_rng(0)
    current = rng.normal(0.4, 0.8, (3, 5, 2, 2, 4)).astype(np.float32)
    v0 = rng.normal(0.0, 0.5, (3, 2, 2, 4)).astype(np.float32)
    valid = np.ones((3, 5), bool)
    valid[1, 3:] = False  # an interval that ended early
    valid[2, 2] = False
    out = lif(jnp.asarray(current), jnp.asarray(v0), 0.9, 1.0, jnp.asarray(valid))
    expected = numpy_lif(current.astype(np.float64), v0.astype(np.float64), 0.9, 1.0, valid)
    assert np.asarray(out[0]).any() and not np.asarray(out[0]).all()  # some spikes, not all
    for got, want in zip(out, expected, strict=True):
        np.testing.assert_allclose(got, want, atol=1e-5)


def test_distributions_against_closed_forms():
    logits = jnp.array([[0.0, np.log(3.0)]])
    cat = nets.Categorical(logits)
    np.testing.assert_allclose(cat.log_prob(jnp.array([1])), [np.log(0.75)], rtol=1e-6)
    np.testing.assert_allclose(cat.entropy(), [-(0.25 * np.log(0.25) + 0.75 * np.log(0.75))], rtol=1e-6)
    g = nets.Gaussian(mean=jnp.array([[1.0]]), log_std=jnp.array([np.log(2.0)]))
    np.testing.assert_allclose(
        g.log_prob(jnp.array([[2.0]])), [-0.5 * 0.25 - np.log(2.0) - 0.5 * np.log(2 * np.pi)], rtol=1e-6
    )
    np.testing.assert_allclose(g.entropy(), [0.5 * np.log(2 * np.pi * np.e * 4.0)], rtol=1e-6)


def test_kl_divergences_against_sums_and_integrals():
    """KL(p || q) of the distillation loss: a sum over the categories, and the Gaussian's
    as a numerical integral of p log(p / q) on a fine grid."""
    p, q = np.array([0.25, 0.75]), np.array([0.6, 0.4])
    cat = lambda probs: nets.Categorical(jnp.log(jnp.asarray(probs))[None])  # noqa: E731
    np.testing.assert_allclose(cat(p).kl(cat(q)), [np.sum(p * np.log(p / q))], rtol=1e-5)
    assert float(cat(p).kl(cat(p))[0]) == 0.0
    x = np.linspace(-30, 30, 600_001)
    log_density = lambda m, s: -0.5 * ((x - m) / s) ** 2 - np.log(s * np.sqrt(2 * np.pi))  # noqa: E731
    log_a, log_b = log_density(1.0, 2.0), log_density(-0.5, 0.7)
    integral = np.sum(np.exp(log_a) * (log_a - log_b)) * (x[1] - x[0])
    gauss = lambda m, s: nets.Gaussian(mean=jnp.array([[m]]), log_std=jnp.array([np.log(s)]))  # noqa: E731
    np.testing.assert_allclose(gauss(1.0, 2.0).kl(gauss(-0.5, 0.7)), [integral], rtol=1e-4)


SHAPES = {
    "ceril": (3, 36, 36, 2),
    "naturecnn": (36, 36, 3),
    "naturecnn_e": (36, 36, 2),
    "snn": (3, 36, 36, 2),
    "state": (3,),
}


@pytest.mark.parametrize("name", sorted(SHAPES))
def test_every_model_runs_under_vmap_over_two_parameter_sets(name):
    spec = nets.make_model(name, obs_shape=SHAPES[name], action_size=1, discrete=False, state_size=3)
    params = jax.vmap(lambda k: spec.init(k, 2))(jax.random.split(jax.random.PRNGKey(0), 2))
    obs = jax.random.uniform(jax.random.PRNGKey(1), (2, 2) + SHAPES[name])
    carry = jax.tree.map(lambda c: jnp.stack([c, c]), spec.initial_carry(2))
    out = jax.jit(jax.vmap(lambda p, o, c: spec.module.apply(p, o, c, jnp.zeros(2, bool))))(params, obs, carry)
    assert out.value.shape == (2, 2) and out.projection.shape == (2, 2, 3) and out.policy.mean.shape == (2, 2, 1)
    # Two parameter sets give two different functions.
    assert np.abs(np.asarray(out.value[0] - out.value[1])).max() > 0


def test_make_model_rejects_bad_names_and_options():
    with pytest.raises(ValueError, match="model"):
        nets.make_model("resnet", obs_shape=(4,), action_size=2, discrete=True, state_size=4)
    with pytest.raises(ValueError, match="leak"):
        nets.make_model("ceril", obs_shape=(3, 36, 36, 2), action_size=2, discrete=True, state_size=4, leak=0.5)


@pytest.mark.parametrize("name", ["ceril", "snn"])
def test_invalid_bins_are_skipped(name):
    """Bins after an irregular decision interval ended hold no time: the features and the
    carry equal those of the valid bins alone (EDeC does not decay, LIF does not leak)."""
    spec = nets.make_model(
        name, obs_shape=(5, 36, 36, 2), action_size=2, discrete=True, state_size=4, channels=(4, 8, 8)
    )
    params = spec.init(jax.random.PRNGKey(0), 2)
    x = jax.random.poisson(jax.random.PRNGKey(1), 0.5, (2, 5, 36, 36, 2)).astype(jnp.float32)
    carry = jax.tree.map(lambda c: c + 0.3, spec.initial_carry(2))
    valid = jnp.array([[True, True, True, False, False]] * 2)
    masked = jax.jit(spec.module.apply)(params, x.at[:, 3:].set(0.0), carry, jnp.zeros(2, bool), valid)
    short = nets.make_model(
        name, obs_shape=(3, 36, 36, 2), action_size=2, discrete=True, state_size=4, channels=(4, 8, 8)
    )
    ref = jax.jit(short.module.apply)(params, x[:, :3], carry, jnp.zeros(2, bool))
    np.testing.assert_allclose(masked.features, ref.features, atol=1e-5)
    for a, b in zip(masked.carry, ref.carry):
        np.testing.assert_allclose(a, b, atol=1e-5)


def test_decay_recurrence_paths_agree_with_masks():
    """Invalid bins hold the state; a start bin cuts the history (also the carry h0)."""
    z = jax.random.normal(jax.random.PRNGKey(0), (3, 7, 4))
    h0 = jax.random.normal(jax.random.PRNGKey(1), (3, 4))
    d = jnp.array([0.5, -0.3, 0.9, 0.0])
    valid = jax.random.bernoulli(jax.random.PRNGKey(2), 0.6, (3, 7))
    starts = jnp.zeros((3, 7), bool).at[0, 4].set(True).at[1, 0].set(True).at[2, 2].set(True)
    valid = valid | starts  # an episode starts at a bin that holds time
    paths = [nets.decay_recurrence(z, h0, d, method, valid, starts) for method in ("unroll", "associative", "scan")]
    ref = np.zeros((3, 7, 4))
    for i in range(3):
        h = np.asarray(h0[i])
        for t in range(7):
            if starts[i, t]:
                h = np.zeros(4)
            if valid[i, t]:
                h = np.asarray(z[i, t]) + np.asarray(d) * h
            ref[i, t] = h
    for y in paths:
        np.testing.assert_allclose(y, ref, atol=1e-5)
    with pytest.raises(ValueError, match="recurrence"):
        nets.decay_recurrence(z, h0, d, "parallel")


def test_decay_init_sets_each_layers_memory():
    """decay_init: one (low, high) for every layer, or one pair per layer."""
    enc = nets.EDeNN(channels=(4, 4), kernels=(3, 3), strides=(1, 1), features=8, decay_init=(9.0, 99.0, -1.0, 1.0))
    x = jnp.zeros((1, 2, 8, 8, 2))
    params = enc.init(jax.random.PRNGKey(0), x, enc.initial_carry(1, 8, 8), jnp.zeros(1, bool))["params"]
    w0, w1 = np.asarray(params["edec_0"]["decay"]), np.asarray(params["edec_1"]["decay"])
    assert np.all((w0 >= 9) & (w0 <= 99)) and np.all(np.abs(w1) <= 1)
    d0 = w0 / (1 + np.abs(w0))
    assert np.all(d0 >= 0.9) and np.all(d0 < 0.99 + 1e-6)
    with pytest.raises(ValueError, match="decay_init"):
        nets.EDeNN(channels=(4, 4), kernels=(3, 3), strides=(1, 1), decay_init=(1.0, 2.0, 3.0)).init(
            jax.random.PRNGKey(0), x, enc.initial_carry(1, 8, 8), jnp.zeros(1, bool)
        )


@pytest.mark.parametrize("kernel,stride", [(8, 4), (4, 2), (3, 1), (5, 2)])
def test_conv2d_same_padding_matches_lax_conv(kernel, stride):
    x = jax.random.normal(jax.random.PRNGKey(0), (2, 21, 30, 2))
    w = jax.random.normal(jax.random.PRNGKey(1), (kernel, kernel, 2, 3))
    want = jax.lax.conv_general_dilated(x, w, (stride, stride), "SAME", dimension_numbers=("NHWC", "HWIO", "NHWC"))
    np.testing.assert_allclose(conv2d(x, w, stride, "same"), want, atol=1e-4)


def test_sequence_projection_equals_streaming_decisions():
    """`every=N` over a sequence of K decisions (an episode starting inside it) gives the
    projections that K calls of one decision each give, carrying the state between them."""
    n, k = 3, 4
    spec = nets.make_model(
        "ceril", obs_shape=(n, 36, 36, 2), action_size=2, discrete=True, state_size=4, channels=(4, 8, 8)
    )
    params = spec.init(jax.random.PRNGKey(0), 2)
    x = jax.random.poisson(jax.random.PRNGKey(1), 0.5, (2, k, n, 36, 36, 2)).astype(jnp.float32)
    valid = jnp.ones((2, k, n), bool).at[1, 1, 2].set(False)
    resets = jnp.zeros((2, k), bool).at[0, 2].set(True)
    carry = jax.tree.map(lambda c: c + 0.3, spec.initial_carry(2))
    stream, c = [], carry
    for j in range(k):
        out = spec.module.apply(params, x[:, j], c, resets[:, j], valid[:, j])
        stream.append(out.projection)
        c = out.carry
    starts = jnp.zeros((2, k, n), bool).at[:, :, 0].set(resets).reshape(2, k * n)
    seq = spec.module.apply(
        params, x.reshape(2, k * n, 36, 36, 2), carry, jnp.zeros(2, bool), valid.reshape(2, k * n), starts, n
    )
    np.testing.assert_allclose(seq.projection, jnp.stack(stream, 1), atol=1e-4)


def numpy_integral(x, h0, reset, valid, starts, lam):
    """The event integral [B, T, H, W], bin by bin in NumPy: lam * I + (positive -
    negative) from the carried h0 [B, H, W, 1] (zero where `reset`), restarted where an
    episode starts, unchanged in a bin outside the decision interval."""
    signed = np.asarray(x, np.float64)[..., 0] - np.asarray(x, np.float64)[..., 1]
    h = np.asarray(h0[..., 0], np.float64) * (1 - np.asarray(reset))[:, None, None]
    integral = np.zeros(signed.shape)
    for t in range(signed.shape[1]):
        for b in range(signed.shape[0]):
            if valid[b, t]:
                h[b] = (0.0 if starts[b, t] else lam) * h[b] + signed[b, t]
        integral[:, t] = h
    return integral


def test_integral_channel_is_a_leaky_sum_of_signed_events():
    """net.integrate: the encoder reads a third channel, sum over bins of decay^age *
    (positive - negative) from the carried integral, reset at episode start and where an
    episode starts inside the sequence, unchanged in a bin past the decision interval;
    checked by feeding a NumPy loop's integral as an explicit third channel to the same
    weights."""
    lam, n = 0.9, 4
    x = jax.random.poisson(jax.random.PRNGKey(1), 0.7, (3, n, 20, 20, 2)).astype(jnp.float32)
    opts = dict(channels=(4, 8), kernels=(3, 3), strides=(2, 1), features=8)
    enc = nets.EDeNN(integrate=lam, **opts)
    carry = jax.tree.map(lambda c: c + 0.5, enc.initial_carry(3, 20, 20))
    reset = jnp.array([False, True, False])
    # env 0: its last bin past the decision interval; env 2: an episode starts at bin 2
    valid = np.ones((3, n), bool)
    valid[0, -1] = False
    starts = np.zeros((3, n), bool)
    starts[2, 2] = True
    masks = (jnp.asarray(valid), jnp.asarray(starts))
    params = enc.init(jax.random.PRNGKey(0), x, carry, reset)
    features, new_carry = enc.apply(params, x, carry, reset, *masks)
    integral = numpy_integral(x, carry[0], reset, valid, starts, lam)
    plain = nets.EDeNN(**opts)
    explicit = jnp.concatenate([x, jnp.asarray(integral, jnp.float32)[..., None]], -1)
    want, want_carry = plain.apply(params, explicit, carry[1:], reset, *masks)
    np.testing.assert_allclose(features, want, atol=1e-4)
    np.testing.assert_allclose(new_carry[0][..., 0], integral[:, -1], atol=1e-4)
    for a, b in zip(new_carry[1:], want_carry):
        np.testing.assert_allclose(a, b, atol=1e-4)


@pytest.mark.parametrize("capacity", [30, 1])
def test_integral_channel_through_the_first_layers_linearity(monkeypatch, capacity):
    """With a block-sparse first layer the integral channel is never formed as an image:
    its convolution is carried through the layer's linearity (EDeC.spatial_with_integral).
    Features, carries and every parameter gradient equal those of a dense encoder fed a
    NumPy loop's integral as an explicit third channel, with the same weights; the counts
    go in as uint8. Capacity 30 fits (the dense fallback replaced by NaNs shows the sparse
    branch ran), 1 falls back to the dense branch."""
    lam, n = 0.9, 3
    x = np.asarray(sparse_events(5, (3, n, 24, 24, 2), blocks_per_image=4, block=2), np.uint8)
    opts = dict(channels=(4, 8), kernels=(4, 3), strides=(2, 1), features=8)
    enc = nets.EDeNN(integrate=lam, sparse_blocks=capacity, **opts)
    carry = jax.tree.map(lambda c: c + 0.5, enc.initial_carry(3, 24, 24))
    carry = (sparse_events(6, (3, 24, 24, 1), blocks_per_image=5, block=2),) + carry[1:]
    reset = jnp.array([False, True, False])
    valid, starts = np.ones((3, n), bool), np.zeros((3, n), bool)
    valid[0, -1], starts[2, 1] = False, True
    masks = (jnp.asarray(valid), jnp.asarray(starts))
    params = enc.init(jax.random.PRNGKey(0), x, carry, reset)
    integral = numpy_integral(x, carry[0], reset, valid, starts, lam)
    explicit = jnp.concatenate([jnp.asarray(x, jnp.float32), jnp.asarray(integral, jnp.float32)[..., None]], -1)
    cot = jax.random.normal(jax.random.PRNGKey(3), (3, 8))

    def run(module, inputs, carry):
        def loss(p):
            features, new_carry = module.apply(p, inputs, carry, reset, *masks)
            return jnp.sum(features * cot), (features, new_carry)

        return jax.jit(jax.grad(loss, has_aux=True))(params)  # one compile, not op by op

    want_grad, (want, want_carry) = run(nets.EDeNN(sparse_blocks=0, **opts), explicit, carry[1:])
    if capacity == 30:  # the first layer's dense fallback (only) gives NaNs
        monkeypatch.setattr(layers, "_dense", lambda images, w, s: conv2d(images.astype(w.dtype), w, s) * jnp.nan)
    grad, (features, new_carry) = run(enc, x, carry)
    np.testing.assert_allclose(features, want, rtol=1e-5, atol=1e-4)
    np.testing.assert_allclose(new_carry[0][..., 0], integral[:, -1], atol=1e-5)
    for a, b in zip(new_carry[1:], want_carry):
        np.testing.assert_allclose(a, b, rtol=1e-5, atol=1e-4)
    for a, b in zip(jax.tree.leaves(grad), jax.tree.leaves(want_grad)):
        np.testing.assert_allclose(a, b, rtol=1e-4, atol=1e-4)
    integral_weights = grad["params"]["edec_0"]["conv"]["kernel"][:, :, 2]
    assert np.abs(np.asarray(integral_weights)).max() > 0  # the gradient reaches the integral's weights


def numpy_dense(x, layer):
    return x @ layer["kernel"] + layer["bias"]


def numpy_heads(h, x):
    """Actor logits and critic value of the (tanh, tanh) heads, in NumPy."""
    actor = np.tanh(numpy_dense(np.tanh(numpy_dense(x, h["actor_0"])), h["actor_1"]))
    critic = np.tanh(numpy_dense(np.tanh(numpy_dense(x, h["critic_0"])), h["critic_1"]))
    return numpy_dense(actor, h["actor_out"]), numpy_dense(critic, h["critic_out"])[:, 0]


@pytest.mark.parametrize("head_input", ["projection", "both"])
def test_heads_can_read_the_projection(head_input):
    """With net.head_input=projection (or both), actor and critic read the projection
    head's estimate of mu (or it after the features): checked against a NumPy forward
    pass of the heads from the features; still no gradient from them into the encoder."""
    spec = small_ceril(hidden=(8, 8), head_input=head_input)
    params = spec.init(jax.random.PRNGKey(0), 3)
    obs = jax.random.uniform(jax.random.PRNGKey(1), (3,) + spec.obs_shape)
    carry, reset = spec.initial_carry(3), jnp.zeros(3, bool)
    out = spec.module.apply(params, obs, carry, reset)
    p = jax.tree.map(np.asarray, params["params"])
    f = np.asarray(out.features)
    mu = numpy_dense(f, p["projection"]["projection"])
    x = mu if head_input == "projection" else np.concatenate([f, mu], axis=-1)
    logits, value = numpy_heads(p["heads"], x)
    np.testing.assert_allclose(out.policy.logits, logits, atol=1e-5)
    np.testing.assert_allclose(out.value, value, atol=1e-5)
    np.testing.assert_allclose(out.head_input, x, atol=1e-5)
    grad = jax.grad(lambda q: spec.module.apply(q, obs, carry, reset).value.sum())(params)["params"]
    assert all(
        float(jnp.abs(g).sum()) == 0.0 for g in jax.tree.leaves(grad["encoder"]) + jax.tree.leaves(grad["projection"])
    )
    with pytest.raises(ValueError, match="head_input"):
        small_ceril(head_input="mu")


def test_heads_can_read_the_last_few_projections():
    """net.head_stack=3: the heads read this decision's projection after the two before
    it in the same episode, oldest first; an episode's first decision repeats itself in
    the earlier places. Checked against projections collected one decision at a time
    and a NumPy forward pass of the heads."""
    spec = small_ceril(hidden=(8, 8), head_input="projection", head_stack=3)
    params = spec.init(jax.random.PRNGKey(0), 2)
    p = jax.tree.map(np.asarray, params["params"])
    obs = jax.random.uniform(jax.random.PRNGKey(1), (6, 2) + spec.obs_shape)
    resets = np.array([[1, 1], [0, 0], [0, 1], [0, 0], [1, 0], [0, 0]], bool)  # env 1 restarts at 2, env 0 at 4
    apply = jax.jit(spec.module.apply)
    carry, projections, start = spec.initial_carry(2), [], np.zeros(2, int)
    for t in range(6):
        out = apply(params, obs[t], carry, jnp.asarray(resets[t]))
        carry = out.carry
        projections.append(np.asarray(out.projection))
        start = np.where(resets[t], t, start)
        expected = np.stack(
            [np.concatenate([projections[max(t - lag, start[b])][b] for lag in (2, 1, 0)]) for b in range(2)]
        )
        np.testing.assert_allclose(out.head_input, expected, atol=1e-6)
        logits, value = numpy_heads(p["heads"], expected)
        np.testing.assert_allclose(out.policy.logits, logits, atol=1e-5)
        np.testing.assert_allclose(out.value, value, atol=1e-5)
    with pytest.raises(ValueError, match="head_stack"):
        small_ceril(head_stack=2)


def sparse_events(key, shape, blocks_per_image, block=4):
    """Event counts [..., H, W, C] in `blocks_per_image` random block x block cells of each
    image (a few pixels each), zeros elsewhere."""
    *lead, h, w, c = shape
    n = int(np.prod(lead))
    rng = np.random.default_rng(key)
    x = np.zeros((n, h, w, c), np.float32)
    for i in range(n):
        cells = rng.choice((h // block) * (w // block), blocks_per_image, replace=False)
        for cell in cells:
            y0, x0 = (cell // (w // block)) * block, (cell % (w // block)) * block
            for _ in range(3):
                x[i, y0 + rng.integers(block), x0 + rng.integers(block), rng.integers(c)] += rng.integers(1, 4)
    return jnp.asarray(x.reshape(shape))


def lax_conv(x, w, stride, padding):
    lead = x.shape[:-3]
    out = jax.lax.conv_general_dilated(
        x.reshape((-1,) + x.shape[-3:]),
        w,
        (stride, stride),
        padding.upper(),
        dimension_numbers=("NHWC", "HWIO", "NHWC"),
    )
    return out.reshape(lead + out.shape[1:])


@pytest.mark.parametrize(
    "kernel,stride,padding,shape",
    [
        (8, 4, "valid", (2, 3, 41, 83, 2)),  # sizes that leave rows and columns unread
        (4, 2, "valid", (4, 12, 18, 3)),
        (8, 4, "same", (2, 40, 80, 2)),
    ],
)
def test_block_sparse_conv2d_matches_lax_conv(monkeypatch, kernel, stride, padding, shape):
    """Within capacity the gathered blocks alone give lax.conv's output and weight
    gradient; above it the dense fallback runs. The dense conv2d is replaced by NaNs to
    show which branch computed each result. (5 cells of events per image occupy at most
    5 blocks, or 20 where "same" padding shifts the block grid: capacity 20 fits, 3 not.)"""
    x = sparse_events(0, shape, blocks_per_image=5, block=stride)
    w = jax.random.normal(jax.random.PRNGKey(1), (kernel, kernel, shape[-1], 6))
    cot = jax.random.normal(jax.random.PRNGKey(2), lax_conv(x, w, stride, padding).shape)
    want = lax_conv(x, w, stride, padding)
    want_grad = jax.grad(lambda w: jnp.sum(lax_conv(x, w, stride, padding) * cot))(w)
    grad = lambda capacity: jax.grad(lambda w: jnp.sum(block_sparse_conv2d(x, w, stride, capacity, padding) * cot))(w)
    np.testing.assert_allclose(block_sparse_conv2d(x, w, stride, 20, padding), want, atol=1e-4)
    np.testing.assert_allclose(grad(20), want_grad, rtol=1e-4, atol=1e-3)
    np.testing.assert_allclose(block_sparse_conv2d(x, w, stride, 3, padding), want, atol=1e-4)  # fallback
    monkeypatch.setattr(layers, "conv2d", lambda x, w, s, padding="valid": conv2d(x, w, s, padding) * jnp.nan)
    np.testing.assert_allclose(block_sparse_conv2d(x, w, stride, 20, padding), want, atol=1e-4)
    np.testing.assert_allclose(grad(20), want_grad, rtol=1e-4, atol=1e-3)
    assert np.all(np.isnan(np.asarray(block_sparse_conv2d(x, w, stride, 3, padding))))


def test_block_sparse_capacity_is_a_budget_for_the_batch(monkeypatch):
    """`capacity` blocks per image on average: one image with 12 occupied blocks and three
    with 2 (18 in all) fit capacity 5 (a budget of 20) on the sparse path, uint8 counts
    as they are, with lax.conv's output and weight gradient; capacity 4 (16) does not."""
    full, few = sparse_events(7, (1, 24, 40, 2), blocks_per_image=12), sparse_events(8, (3, 24, 40, 2), 2)
    x = np.asarray(jnp.concatenate([full, few]), np.uint8)
    w = jax.random.normal(jax.random.PRNGKey(1), (8, 8, 2, 5))
    want = lax_conv(jnp.asarray(x, jnp.float32), w, 4, "valid")
    cot = jax.random.normal(jax.random.PRNGKey(2), want.shape)
    want_grad = jax.grad(lambda w: jnp.sum(lax_conv(jnp.asarray(x, jnp.float32), w, 4, "valid") * cot))(w)
    monkeypatch.setattr(layers, "conv2d", lambda x, w, s, padding="valid": conv2d(x, w, s, padding) * jnp.nan)
    grad = jax.grad(lambda w: jnp.sum(block_sparse_conv2d(x, w, 4, 5) * cot))(w)
    np.testing.assert_allclose(block_sparse_conv2d(x, w, 4, 5), want, atol=1e-4)
    np.testing.assert_allclose(grad, want_grad, rtol=1e-4, atol=1e-3)
    assert np.all(np.isnan(np.asarray(block_sparse_conv2d(x, w, 4, 4))))


def test_block_sparse_vmapped_members_share_one_branch(monkeypatch):
    """vmapped (seeds in one program, each its own kernel) the layer still branches: the
    sparse path for all when every member fits (the dense one replaced by NaNs shows it
    did not run), with each member's lax.conv output and weight gradient; the dense path
    for all when one member does not fit."""
    x = jnp.stack([sparse_events(9 + i, (2, 24, 40, 2), blocks_per_image=3) for i in range(3)])
    w = jax.random.normal(jax.random.PRNGKey(1), (3, 8, 8, 2, 5))
    want = jax.vmap(lambda x, w: lax_conv(x, w, 4, "valid"))(x, w)
    cot = jax.random.normal(jax.random.PRNGKey(2), want.shape)
    loss = lambda conv: lambda w, x, c: jnp.sum(conv(x, w) * c)  # noqa: E731
    want_grad = jax.vmap(jax.grad(loss(lambda x, w: lax_conv(x, w, 4, "valid"))))(w, x, cot)
    monkeypatch.setattr(layers, "conv2d", lambda x, w, s, padding="valid": conv2d(x, w, s, padding) * jnp.nan)
    sparse = lambda capacity: lambda x, w: block_sparse_conv2d(x, w, 4, capacity)  # noqa: E731
    np.testing.assert_allclose(jax.vmap(sparse(3))(x, w), want, atol=1e-4)
    np.testing.assert_allclose(jax.vmap(jax.grad(loss(sparse(3))))(w, x, cot), want_grad, rtol=1e-4, atol=1e-3)
    fuller = x.at[1, 0].set(sparse_events(12, (24, 40, 2), blocks_per_image=12))  # member 1: 15 blocks > 2 x 3
    assert np.all(np.isnan(np.asarray(jax.vmap(sparse(3))(fuller, w))))


@pytest.mark.parametrize("name", ["ceril", "naturecnn_e", "snn"])
def test_event_models_sparse_first_layer_equals_dense(name):
    """The models that read events take the block-sparse first layer by default: outputs
    and gradients equal those of the same parameters with sparse_blocks=0 (dense)."""
    shape = (3, 24, 48, 2) if name != "naturecnn_e" else (24, 48, 2)
    opts = dict(
        obs_shape=shape,
        action_size=2,
        discrete=True,
        state_size=4,
        channels=(4, 8),
        kernels=(8, 4),
        strides=(4, 2),
        detach_encoder=False,
    )
    sparse, dense = nets.make_model(name, **opts), nets.make_model(name, **opts, sparse_blocks=0)
    assert sparse.module.encoder.sparse_blocks == layers.SPARSE_BLOCKS and dense.module.encoder.sparse_blocks == 0
    params = sparse.init(jax.random.PRNGKey(0), 3)
    x = sparse_events(3, (3,) + shape, blocks_per_image=6)
    carry = jax.tree.map(lambda c: c + 0.1, sparse.initial_carry(3))

    def run(spec):
        def loss(p):
            out = spec.module.apply(p, x, carry, jnp.zeros(3, bool))
            return jnp.sum(out.value) + jnp.sum(out.projection**2), out

        return jax.jit(jax.grad(loss, has_aux=True))(params)

    (g_sparse, out_sparse), (g_dense, out_dense) = run(sparse), run(dense)
    np.testing.assert_allclose(out_sparse.features, out_dense.features, rtol=1e-4, atol=1e-5)
    for a, b in zip(jax.tree.leaves(g_sparse), jax.tree.leaves(g_dense)):
        np.testing.assert_allclose(a, b, rtol=1e-3, atol=1e-4)
    encoder = g_sparse["params"]["encoder"]
    first = encoder["edec_0"]["conv"] if name == "ceril" else encoder["conv_0"]
    assert np.abs(np.asarray(first["kernel"])).max() > 0  # the gradient reaches the sparse layer's kernel
