"""Stage 3 pieces: the Euler integrator, cached vs uncached sampling, AR decoding, masks, normalisation, bins."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from flax import nnx

from vipra_jax.models.policy_model import ActionShape, PolicyModel
from vipra_jax.models.transformer import TransformerShape
from vipra_jax.models.video_model import VideoModelShape
from vipra_jax.policy import sampling
from vipra_jax.policy.normalize import ActionBins, ActionStats
from vipra_jax.train.finetune_objective import FlowMatching, make_loss_fn, sample_time

T = TransformerShape(width=32, depth=2, heads=4, kv_heads=2, mlp_dim=64)
VIDEO = VideoModelShape(
    T, "minilm", 0, text_len=6, image_codes=16, image_tokens=9, latent_codes=8, codes_per_transition=4, latent_chunk=14
)


def _batch(b=2, seed=0):
    r = np.random.default_rng(seed)
    out = {
        "text_features": r.normal(size=(b, 6, 384)).astype(np.float32),
        "text_valid": np.ones((b, 6), bool),
        "frames": r.integers(0, 16, (b, 2, 9)).astype(np.int32),
        "future": r.integers(0, 16, (b, 9)).astype(np.int32),
        "actions": r.normal(size=(b, 14, 7)).astype(np.float32),
        "action_tokens": r.integers(0, 256, (b, 98)).astype(np.int32),
    }
    return {k: jnp.asarray(v) for k, v in out.items()}


def test_euler_integrates_a_constant_field_exactly_and_a_linear_one_to_eulers_error():
    x0 = jnp.ones((3, 14, 7))
    c = jnp.linspace(-1, 1, 7)
    x1 = sampling.euler_integrate(lambda x, t: jnp.broadcast_to(c, x.shape), x0, 10)
    np.testing.assert_allclose(np.asarray(x1), np.asarray(x0 + c), atol=1e-6)
    lam = -0.7
    for n in (10, 100):
        x = sampling.euler_integrate(lambda x, t: lam * x, x0, n)
        np.testing.assert_allclose(np.asarray(x), (1 + lam / n) ** n, rtol=1e-5)  # Euler's closed form
    err10 = abs((1 + lam / 10) ** 10 - np.exp(lam))
    err100 = abs((1 + lam / 100) ** 100 - np.exp(lam))
    assert err100 < err10 / 8  # first order: 10x the steps, ~10x less error
    # a time-dependent field v = 2t integrates to sum_k 2 t_k dt = 1 - 1/n (left Riemann sum of t^2)
    xt = sampling.euler_integrate(lambda x, t: 2 * t[:, None, None] * jnp.ones_like(x), jnp.zeros((1, 1, 1)), 10)
    np.testing.assert_allclose(float(xt[0, 0, 0]), 0.9, atol=1e-6)


@pytest.mark.parametrize("attention", ["causal", "bidirectional"])
def test_cached_and_uncached_sampling_agree(attention):
    model = PolicyModel(VIDEO, ActionShape(action_attention=attention), rngs=nnx.Rngs(0))
    batch = _batch()
    noise = jax.random.normal(jax.random.key(1), (2, 14, 7))
    cached = jax.jit(lambda m, b, n: sampling.sample_fm(m, b, n, 10))(model, batch, noise)
    uncached = jax.jit(lambda m, b, n: sampling.euler_uncached(m, b, n, 10))(model, batch, noise)
    np.testing.assert_allclose(np.asarray(cached), np.asarray(uncached), atol=2e-5)
    assert float(jnp.abs(cached - noise).max()) > 1e-3  # the field moved the sample


def test_action_block_masks():
    causal = PolicyModel(VIDEO, ActionShape(future_frame_loss=True), rngs=nnx.Rngs(0))
    m = np.asarray(causal.training_mask(1, 5, 3)[0])  # prefix 5, future 3, actions 14
    assert m[:5, 5:].sum() == 0  # the prefix never sees future or actions
    assert np.array_equal(m[5:8, 5:8], np.tril(np.ones((3, 3), bool))) and m[5:8, 8:].sum() == 0
    assert m[8:, :8].all()  # +SP3: actions see the prefix and the future frame before them
    assert np.array_equal(m[8:, 8:], np.tril(np.ones((14, 14), bool)))
    bidir = PolicyModel(VIDEO, ActionShape(action_attention="bidirectional"), rngs=nnx.Rngs(0))
    assert np.asarray(bidir.training_mask(1, 5, 0)[0])[5:, 5:].all()


def test_ar_decoding_equals_teacher_forced_argmax():
    model = PolicyModel(VIDEO, ActionShape(kind="ar"), rngs=nnx.Rngs(0))
    batch = _batch()
    tokens = jax.jit(sampling.decode_ar)(model, batch)
    assert tokens.shape == (2, 98)
    h, aux = model.full_forward(batch, model.embed_action_tokens(tokens))
    logits = model.bin_head(jnp.concatenate([aux["last_context"], h[:, :-1]], axis=1))
    np.testing.assert_array_equal(np.asarray(jnp.argmax(logits, -1)), np.asarray(tokens))


def _sp3(kind="fm"):
    return PolicyModel(VIDEO, ActionShape(kind=kind, future_frame_loss=True), rngs=nnx.Rngs(0))


def test_sp3_generates_the_future_frame_greedily_before_the_actions():
    model, batch = _sp3(), _batch()
    cache, h_last, future = jax.jit(sampling.context)(model, batch)
    assert future.shape == (2, 9) and int(future.min()) >= 0 and int(future.max()) < VIDEO.image_codes
    assert cache.k.shape[2] == model.prefix(batch)[0].k.shape[2] + 9 + 1  # prefix + 9 codes + <eov>
    # greedy: each generated code is the argmax of the teacher-forced logits over prefix + the codes before it
    _, aux = model.full_forward({**batch, "future": future}, jnp.zeros((2, 14, 32)), with_future=True)
    np.testing.assert_array_equal(np.asarray(jnp.argmax(aux["future"][..., :16], -1)), np.asarray(future))
    # the cached generation's context equals the teacher-forced one (one pass over the generated frame)
    forced, h_forced = model.append_future(model.prefix(batch)[0], future)
    np.testing.assert_allclose(np.asarray(cache.k), np.asarray(forced.k), atol=2e-5)
    np.testing.assert_allclose(np.asarray(h_last), np.asarray(h_forced), atol=2e-5)


def test_sp3_actions_attend_to_the_generated_future_frame():
    model, batch = _sp3(), _batch()
    noise = jax.random.normal(jax.random.key(1), (2, 14, 7))
    actions = jax.jit(lambda m, b, n: sampling.sample_fm(m, b, n, 10))(model, batch, noise)
    _, _, future = sampling.context(model, batch)
    # the sampler is the uncached reference on [prefix | generated frame | actions]
    reference = sampling.euler_uncached(model, {**batch, "future": future}, noise, 10)
    np.testing.assert_allclose(np.asarray(actions), np.asarray(reference), atol=2e-5)
    # another future frame in the context gives other actions: the action tokens attend to it
    prefix, _ = model.prefix(batch)
    other = (future + 1) % VIDEO.image_codes
    moved = sampling.euler(model, model.append_future(prefix, other)[0], noise, 10)
    same = sampling.euler(model, model.append_future(prefix, future)[0], noise, 10)
    np.testing.assert_allclose(np.asarray(same), np.asarray(actions), atol=2e-5)
    assert float(jnp.abs(moved - actions).max()) > 1e-3
    # without +SP3 the context is the prefix alone: no frame is generated
    plain = PolicyModel(VIDEO, ActionShape(), rngs=nnx.Rngs(0))
    cache, _, none = sampling.context(plain, batch)
    assert none is None and cache.k.shape[2] == prefix.k.shape[2]


def test_sp3_ar_decoding_follows_the_generated_frame():
    model, batch = _sp3("ar"), _batch()
    tokens = jax.jit(sampling.decode_ar)(model, batch)
    _, _, future = sampling.context(model, batch)
    h, aux = model.full_forward({**batch, "future": future}, model.embed_action_tokens(tokens), with_future=True)
    logits = model.bin_head(jnp.concatenate([aux["last_context"], h[:, :-1]], axis=1))
    np.testing.assert_array_equal(np.asarray(jnp.argmax(logits, -1)), np.asarray(tokens))


def test_fm_time_sampling_and_loss_terms():
    t = np.asarray(sample_time(jax.random.key(0), 20_000, FlowMatching()))
    assert t.min() >= 0 and t.max() <= 0.999
    # B ~ Beta(1.5, 1) has mean 0.6, so t = 0.999 (1 - B) has mean ~0.4: more samples near the noise end
    assert abs(t.mean() - 0.999 * 0.4) < 0.01 and (t < 0.5).mean() > 0.6
    sp3 = PolicyModel(VIDEO, ActionShape(future_frame_loss=True), rngs=nnx.Rngs(0))
    _, m = make_loss_fn(FlowMatching())(sp3, _batch(), 0, jax.random.key(0), None)
    assert set(m) == {"fm", "ce/future", "acc/future", "loss"}
    np.testing.assert_allclose(float(m["loss"]), float(m["fm"] + m["ce/future"]), rtol=1e-6)
    ar = PolicyModel(VIDEO, ActionShape(kind="ar"), rngs=nnx.Rngs(0))
    _, m = make_loss_fn(FlowMatching())(ar, _batch(), 0, jax.random.key(0), None)
    assert set(m) == {"ce/actions", "acc/actions", "loss"} and abs(float(m["loss"]) - np.log(256)) < 0.5


def test_fm_loss_falls_on_a_learnable_map():
    model = PolicyModel(VIDEO, ActionShape(dropout=0.0), rngs=nnx.Rngs(0))
    from vipra_jax.train.optim import OptimConfig, build_optimizer
    from vipra_jax.train.state import init_state, make_train_step

    tx = build_optimizer(OptimConfig(lr=3e-3), nnx.state(model, nnx.Param))
    graphdef, state = init_state(model, tx, 0)
    step = jax.jit(make_train_step(graphdef, tx, make_loss_fn(FlowMatching())))
    losses = []
    for i in range(60):
        b = _batch(8, seed=i % 4)
        sign = (b["frames"][:, 1, :1] % 2 * 2 - 1).astype(jnp.float32)  # the chunk is a function of the frame
        state, m = step(state, {**b, "actions": jnp.broadcast_to(sign[:, :, None], (8, 14, 7))})
        losses.append(float(m["loss"]))
    assert np.mean(losses[-10:]) < 0.5 * np.mean(losses[:10]), losses


def test_normalisation_inverts_and_leaves_the_gripper_raw():
    r = np.random.default_rng(0)
    a = np.concatenate([r.normal(0.01, 0.02, (500, 6)), r.choice([-1.0, 1.0], (500, 1))], 1).astype(np.float32)
    stats = ActionStats.fit(a)
    z = stats.normalize(a)
    np.testing.assert_allclose(z[:, :6].mean(0), 0, atol=1e-4)
    np.testing.assert_allclose(z[:, :6].std(0), 1, atol=1e-3)
    np.testing.assert_array_equal(z[:, 6], a[:, 6])
    np.testing.assert_allclose(stats.denormalize(z), a, atol=1e-6)
    again = ActionStats.from_json(stats.to_json().decode())
    np.testing.assert_allclose(again.denormalize(z), a, atol=1e-6)


def test_quantile_bins_round_trip():
    r = np.random.default_rng(0)
    a = r.normal(size=(4000, 7)).astype(np.float32)
    bins = ActionBins.fit(a, 64)
    tok = bins.encode(a)
    assert tok.min() >= 0 and tok.max() == 63
    counts = np.bincount(tok[:, 0], minlength=64)
    assert counts.min() > 0.5 * counts.mean()  # quantile bins are evenly filled
    values = np.asarray(bins.values).T  # [64, 7]
    np.testing.assert_array_equal(bins.encode(values), np.tile(np.arange(64)[:, None], (1, 7)))
    inner = (np.abs(a) < 1.5).all(1)
    assert np.abs(bins.decode(tok) - a)[inner].max() < 0.15  # within a bin width where data are dense
    np.testing.assert_allclose(np.asarray(bins.decode(jnp.asarray(tok[:5]))), bins.decode(tok[:5]), atol=1e-6)
    assert ActionBins.from_json(bins.to_json().decode()) == bins


def test_policy_acts_on_frames_and_instructions():
    from vipra_jax.models.text import BPETokenizer
    from vipra_jax.models.vq_tokenizer import TokenizerShape, VQTokenizer
    from vipra_jax.policy.policy import Policy, TextRows

    bpe = BPETokenizer.train(["put carrot on plate", "stack the green block on the yellow block"], 300)
    shape = dataclasses.replace(VIDEO, text_encoder="bpe", text_vocab=bpe.vocab_size)
    model = PolicyModel(shape, ActionShape(), rngs=nnx.Rngs(0))
    tok = VQTokenizer(TokenizerShape(image_size=24, channels=8, downsample=8, levels=(4, 4)), rngs=nnx.Rngs(0))
    stats = ActionStats((0.1,) * 6 + (0.0,), (2.0,) * 6 + (1.0,))
    policy = Policy(model, tok, stats, TextRows("bpe", 6, bpe), flow_steps=10)
    frames = np.random.default_rng(0).integers(0, 256, (3, 2, 24, 24, 3), dtype=np.uint8)
    instr = ["put carrot on plate"] * 2 + ["stack the green block on the yellow block"]
    a = policy.act(frames, instr, seed=0)
    assert a.shape == (3, 14, 7) and np.isfinite(a).all()
    np.testing.assert_array_equal(policy.act(frames, instr, seed=0), a)  # the seed fixes the noise
    assert not np.allclose(policy.act(frames, instr, seed=1), a)
    # it is the un-normalised chunk of the same sampler on the tokenised frames
    tokens = tok.tokenize(jnp.asarray(frames.reshape(6, 24, 24, 3), jnp.float32) / 255).reshape(3, 2, 9)
    rows = {k: jnp.asarray(v) for k, v in policy.text.rows(instr).items()}
    noise = jax.random.normal(jax.random.PRNGKey(0), (3, 14, 7))
    z = sampling.sample_fm(model, {"frames": tokens, **rows}, noise, 10)
    np.testing.assert_allclose(a, np.asarray(stats.denormalize(z)), atol=1e-5)
    with pytest.raises(ValueError, match=r"frames: expected uint8 \[B, 2, 24, 24, 3\]"):
        policy.act(frames[:, :1], instr)
