"""Stage 3 pieces: the heads behind one interface, the Euler integrator, cached vs uncached sampling, AR decoding,
masks, normalisation, bins, the typed batches' specs."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from flax import nnx

from vipra_jax.loaders.policy import make_head
from vipra_jax.models import sampling
from vipra_jax.models.action_norm import ActionBins, ActionStats
from vipra_jax.models.ar_head import BinnedHead
from vipra_jax.models.batch import Actions, BatchError, Observation, check, fake
from vipra_jax.models.fm_head import FlowMatching, FlowMatchingHead, sample_time
from vipra_jax.models.transformer import TransformerShape
from vipra_jax.models.video_action_head import ActionShape, VideoActionHead
from vipra_jax.models.video_model import VideoModelShape
from vipra_jax.train.finetune_objective import make_loss_fn

T = TransformerShape(width=32, depth=2, heads=4, kv_heads=2, mlp_dim=64)
VIDEO = VideoModelShape(
    T, "minilm", 0, text_len=6, image_codes=16, image_tokens=9, latent_codes=8, codes_per_transition=4, latent_chunk=14
)


def _batch(b=2, seed=0) -> tuple[Observation, Actions]:
    r = np.random.default_rng(seed)
    obs = Observation.from_dict(
        {
            "text_features": r.normal(size=(b, 6, 384)).astype(np.float32),
            "text_valid": np.ones((b, 6), bool),
            "frames": r.integers(0, 16, (b, 2, 9)).astype(np.int32),
            "future": r.integers(0, 16, (b, 9)).astype(np.int32),
        }
    )
    actions = Actions(r.normal(size=(b, 14, 7)).astype(np.float32), r.integers(0, 256, (b, 98)).astype(np.int32))
    return jax.tree.map(jnp.asarray, (obs, actions))


def _obs(b=2, seed=0) -> Observation:
    return _batch(b, seed)[0]


def _model(**action) -> VideoActionHead:
    return make_head(VIDEO, ActionShape(**action), rngs=nnx.Rngs(0))


def test_the_factory_picks_the_head_and_both_share_the_interface():
    fm, ar = _model(), _model(head="ar")
    assert type(fm) is FlowMatchingHead and type(ar) is BinnedHead
    assert (fm.action_tokens, ar.action_tokens) == (14, 98)
    # the video model's parameters come first from the same rngs: both heads start from the same video weights
    for a, b in zip(jax.tree.leaves(nnx.state(fm.video)), jax.tree.leaves(nnx.state(ar.video)), strict=True):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    obs, actions = _batch()
    for model, term in ((fm, "fm"), (ar, "ce/actions")):
        loss, m = model.compute_loss(jax.random.key(0), obs.replace(future=None), actions)
        assert term in m and float(loss) == float(m["loss"]) and np.isfinite(float(loss))
    with pytest.raises(Exception, match="finetune.model.head"):
        make_head(VIDEO, ActionShape(head="diffusion"), rngs=nnx.Rngs(0))
    with pytest.raises(ValueError, match="needs its action bins"):
        ar.sample_actions(jax.random.key(0), obs)


def test_specs_describe_the_batches_the_models_read():
    for model in (_model(), _model(head="ar", future_frame_loss=True)):
        spec_obs, spec_act = model.inputs_spec(3)
        obs, actions = fake(spec_obs), fake(spec_act)
        check((obs, actions), (spec_obs, spec_act))
        assert (obs.future is None) != model.action.future_frame_loss and obs.frames.shape == (3, 2, 9)
        assert (actions.tokens is None) == isinstance(model, FlowMatchingHead)
        jax.eval_shape(lambda o, a, m=model: m.compute_loss(jax.random.key(0), o, a), spec_obs, spec_act)
    spec_obs, _ = _model().inputs_spec(3)
    with pytest.raises(BatchError, match=r"obs\.frames: expected int32 \[3, 2, 9\], got int32 \[3, 2, 8\]"):
        check(fake(spec_obs).replace(frames=jnp.zeros((3, 2, 8), jnp.int32)), spec_obs, "obs")
    with pytest.raises(BatchError, match=r"obs\.future: not expected"):
        check(fake(spec_obs).replace(future=jnp.zeros((3, 9), jnp.int32)), spec_obs, "obs")


def test_observations_from_dicts_name_the_bad_field():
    text = {"text_valid": np.ones((2, 6), bool), "text_ids": np.zeros((2, 6), np.int32)}
    obs = Observation.from_dict({**text, "frames": np.zeros((2, 2, 9), np.int32)})
    assert obs.text.features is None and obs.future is None and obs.batch_size == 2
    with pytest.raises(BatchError, match="exactly one of text_ids"):
        Observation.from_dict({**text, "text_features": np.zeros((2, 6, 384)), "frames": obs.frames})
    with pytest.raises(BatchError, match="observation: unknown field 'action_tokens'"):
        Observation.from_dict({**text, "frames": obs.frames, "action_tokens": obs.frames})
    with pytest.raises(BatchError, match="no frames"):
        Observation.from_dict(text)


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
    model = _model(action_attention=attention)
    obs = _obs()
    key = jax.random.key(1)
    noise = jax.random.normal(key, (2, 14, 7))  # what sample_actions draws from one key
    cached = jax.jit(lambda m, o, k: m.sample_actions(k, o))(model, obs, key)
    uncached = jax.jit(lambda m, o, n: m.integrate_uncached(o, n))(model, obs, noise)
    np.testing.assert_allclose(np.asarray(cached), np.asarray(uncached), atol=2e-5)
    assert float(jnp.abs(cached - noise).max()) > 1e-3  # the field moved the sample
    # the unrolled Euler loop (FlowMatching.unroll, for launch-bound batch-1 latency) is the same integrator
    model.flow = dataclasses.replace(model.flow, unroll=True)
    unrolled = jax.jit(lambda m, o, k: m.sample_actions(k, o))(model, obs, key)
    np.testing.assert_allclose(np.asarray(unrolled), np.asarray(cached), atol=1e-5)
    model.flow = dataclasses.replace(model.flow, unroll=False)
    # one key per example: each example's noise, hence its sample, is its own whatever the batch around it
    keys = jax.random.split(key, 2)
    both = model.sample_actions(keys, obs)
    alone = model.sample_actions(keys[1:], jax.tree.map(lambda x: x[1:], obs))
    np.testing.assert_allclose(np.asarray(both[1:]), np.asarray(alone), atol=2e-5)


def test_action_block_masks():
    causal = _model(future_frame_loss=True)
    m = np.asarray(causal.training_mask(1, 5, 3)[0])  # prefix 5, future 3, actions 14
    assert m[:5, 5:].sum() == 0  # the prefix never sees future or actions
    assert np.array_equal(m[5:8, 5:8], np.tril(np.ones((3, 3), bool))) and m[5:8, 8:].sum() == 0
    assert m[8:, :8].all()  # +SP3: actions see the prefix and the future frame before them
    assert np.array_equal(m[8:, 8:], np.tril(np.ones((14, 14), bool)))
    bidir = _model(action_attention="bidirectional")
    assert np.asarray(bidir.training_mask(1, 5, 0)[0])[5:, 5:].all()
    ar = _model(head="ar", action_attention="bidirectional")  # AR decodes left to right whatever the setting
    assert np.array_equal(np.asarray(ar.training_mask(1, 5, 0)[0])[5:, 5:], np.tril(np.ones((98, 98), bool)))


def test_ar_decoding_equals_teacher_forced_argmax_and_samples_the_bin_values():
    r = np.random.default_rng(0)
    bins = ActionBins.fit(r.normal(size=(500, 7)), 256)
    model = make_head(VIDEO, ActionShape(head="ar"), rngs=nnx.Rngs(0), bins=bins)
    obs = _obs()
    tokens = jax.jit(lambda m, o: m.decode(o))(model, obs)
    assert tokens.shape == (2, 98)
    h, aux = model.full_forward(obs, model.embed_action_tokens(tokens))
    logits = model.bin_head(jnp.concatenate([aux["last_context"], h[:, :-1]], axis=1))
    np.testing.assert_array_equal(np.asarray(jnp.argmax(logits, -1)), np.asarray(tokens))
    a = jax.jit(lambda m, o, k: m.sample_actions(k, o))(model, obs, jax.random.key(5))
    np.testing.assert_array_equal(np.asarray(a), bins.decode(np.asarray(tokens).reshape(2, 14, 7)))
    assert model.head_files() == {"bins.json": bins.to_json()}
    with pytest.raises(ValueError, match="action bins: 7 dimensions x 256 bins, the head has 7 x 64"):
        make_head(VIDEO, ActionShape(head="ar", bins=64), rngs=nnx.Rngs(0), bins=bins)


def _sp3(kind="fm"):
    return _model(head=kind, future_frame_loss=True)


def test_sp3_generates_the_future_frame_greedily_before_the_actions():
    model, obs = _sp3(), _obs()
    cache, h_last, future = jax.jit(lambda m, o: m.context(o))(model, obs)
    assert future.shape == (2, 9) and int(future.min()) >= 0 and int(future.max()) < VIDEO.image_codes
    assert cache.k.shape[2] == model.prefix(obs)[0].k.shape[2] + 9 + 1  # prefix + 9 codes + <eov>
    # greedy: each generated code is the argmax of the teacher-forced logits over prefix + the codes before it
    _, aux = model.full_forward(obs.replace(future=future), jnp.zeros((2, 14, 32)), with_future=True)
    np.testing.assert_array_equal(np.asarray(jnp.argmax(aux["future"][..., :16], -1)), np.asarray(future))
    # the cached generation's context equals the teacher-forced one (one pass over the generated frame)
    forced, h_forced = model.append_future(model.prefix(obs)[0], future)
    np.testing.assert_allclose(np.asarray(cache.k), np.asarray(forced.k), atol=2e-5)
    np.testing.assert_allclose(np.asarray(h_last), np.asarray(h_forced), atol=2e-5)


def test_sp3_actions_attend_to_the_generated_future_frame():
    model, obs = _sp3(), _obs()
    key = jax.random.key(1)
    noise = jax.random.normal(key, (2, 14, 7))
    actions = jax.jit(lambda m, o, k: m.sample_actions(k, o))(model, obs, key)
    _, _, future = model.context(obs)
    # the sampler is the uncached reference on [prefix | generated frame | actions]
    reference = model.integrate_uncached(obs.replace(future=future), noise)
    np.testing.assert_allclose(np.asarray(actions), np.asarray(reference), atol=2e-5)
    # another future frame in the context gives other actions: the action tokens attend to it
    prefix, _ = model.prefix(obs)
    other = (future + 1) % VIDEO.image_codes
    moved = model.integrate(model.append_future(prefix, other)[0], noise)
    same = model.integrate(model.append_future(prefix, future)[0], noise)
    np.testing.assert_allclose(np.asarray(same), np.asarray(actions), atol=2e-5)
    assert float(jnp.abs(moved - actions).max()) > 1e-3
    # without +SP3 the context is the prefix alone: no frame is generated
    cache, _, none = _model().context(obs)
    assert none is None and cache.k.shape[2] == prefix.k.shape[2]


def test_sp3_ar_decoding_follows_the_generated_frame():
    model, obs = _sp3("ar"), _obs()
    tokens = jax.jit(lambda m, o: m.decode(o))(model, obs)
    _, _, future = model.context(obs)
    h, aux = model.full_forward(obs.replace(future=future), model.embed_action_tokens(tokens), with_future=True)
    logits = model.bin_head(jnp.concatenate([aux["last_context"], h[:, :-1]], axis=1))
    np.testing.assert_array_equal(np.asarray(jnp.argmax(logits, -1)), np.asarray(tokens))


def test_fm_time_sampling_and_loss_terms():
    t = np.asarray(sample_time(jax.random.key(0), 20_000, FlowMatching()))
    assert t.min() >= 0 and t.max() <= 0.999
    # B ~ Beta(1.5, 1) has mean 0.6, so t = 0.999 (1 - B) has mean ~0.4: more samples near the noise end
    assert abs(t.mean() - 0.999 * 0.4) < 0.01 and (t < 0.5).mean() > 0.6
    sp3 = _sp3()
    _, m = make_loss_fn()(sp3, _batch(), 0, jax.random.key(0), None)
    assert set(m) == {"fm", "ce/future", "acc/future", "loss"}
    np.testing.assert_allclose(float(m["loss"]), float(m["fm"] + m["ce/future"]), rtol=1e-6)
    heavy = make_head(VIDEO, ActionShape(future_frame_loss=True), rngs=nnx.Rngs(0), future_frame_weight=3.0)
    _, m3 = make_loss_fn()(heavy, _batch(), 0, jax.random.key(0), None)
    np.testing.assert_allclose(float(m3["loss"]), float(m["fm"] + 3 * m["ce/future"]), rtol=1e-6)
    ar = _model(head="ar")
    _, m = make_loss_fn()(ar, _batch(), 0, jax.random.key(0), None)
    assert set(m) == {"ce/actions", "acc/actions", "loss"} and abs(float(m["loss"]) - np.log(256)) < 0.5


def test_fm_loss_falls_on_a_learnable_map():
    model = _model(dropout=0.0)
    from vipra_jax.train.optim import OptimConfig, build_optimizer
    from vipra_jax.train.state import init_state, make_train_step

    tx = build_optimizer(OptimConfig(lr=3e-3), nnx.state(model, nnx.Param))
    graphdef, state = init_state(model, tx, 0)
    step = jax.jit(make_train_step(graphdef, tx, make_loss_fn()))
    losses = []
    for i in range(60):
        obs, _ = _batch(8, seed=i % 4)
        sign = (obs.frames[:, 1, :1] % 2 * 2 - 1).astype(jnp.float32)  # the chunk is a function of the frame
        state, m = step(state, (obs, Actions(jnp.broadcast_to(sign[:, :, None], (8, 14, 7)))))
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
    model = make_head(shape, ActionShape(), rngs=nnx.Rngs(0), flow=FlowMatching(steps=10))
    tok = VQTokenizer(TokenizerShape(image_size=24, channels=8, downsample=8, levels=(4, 4)), rngs=nnx.Rngs(0))
    stats = ActionStats((0.1,) * 6 + (0.0,), (2.0,) * 6 + (1.0,))
    policy = Policy(model, tok, stats, TextRows("bpe", 6, bpe))
    frames = np.random.default_rng(0).integers(0, 256, (3, 2, 24, 24, 3), dtype=np.uint8)
    instr = ["put carrot on plate"] * 2 + ["stack the green block on the yellow block"]
    a = policy.act(frames, instr, seed=0)
    assert a.shape == (3, 14, 7) and np.isfinite(a).all()
    np.testing.assert_array_equal(policy.act(frames, instr, seed=0), a)  # the seed fixes the noise
    assert not np.allclose(policy.act(frames, instr, seed=1), a)
    # it is the un-normalised chunk of the same sampler on the tokenised frames
    tokens = tok.tokenize(jnp.asarray(frames.reshape(6, 24, 24, 3), jnp.float32) / 255).reshape(3, 2, 9)
    rows = jax.tree.map(jnp.asarray, policy.text.rows(instr))
    assert rows.ids.shape == (3, 6) and rows.features is None
    noise = jax.random.normal(jax.random.PRNGKey(0), (3, 14, 7))
    z = model.integrate(model.context(Observation(rows, tokens))[0], noise)
    np.testing.assert_allclose(a, np.asarray(stats.denormalize(z)), atol=1e-5)
    with pytest.raises(ValueError, match=r"frames: expected uint8 \[B, 2, 24, 24, 3\]"):
        policy.act(frames[:, :1], instr)
    for bad, fragment in (
        (frames.astype(np.float32) / 255, "got dtype float32"),  # [0, 1] floats
        (frames.astype(np.int32) + 100, "got dtype int32"),  # values of 300
        (np.full(frames.shape, np.nan, np.float32), "got dtype float32"),
        (frames > 128, "got dtype bool"),
    ):
        with pytest.raises(
            ValueError, match=r"^policy: frames: expected uint8 .*\(pixel values 0\.\.255\), " + fragment
        ):
            policy.act(bad, instr)
    with pytest.raises(ValueError, match=r"^policy: instructions: expected a sequence of B strings, got str$"):
        policy.act(frames[:1], "put carrot on plate")
    with pytest.raises(ValueError, match=r"^policy: instructions: .* got list with non-strings in it$"):
        policy.act(frames[:1], [3])
    with pytest.raises(ValueError, match=r"^policy: frames: an empty batch \(B = 0\)"):
        policy.act(frames[:0], [])
