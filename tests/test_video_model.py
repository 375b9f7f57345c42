"""The multimodal video model: sequence layout, ablation switches, causality across segments, the loss."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from flax import nnx

from vipra_jax.models.batch import TokenBatch, check
from vipra_jax.models.transformer import TransformerShape
from vipra_jax.models.video_model import VideoModel, VideoModelShape
from vipra_jax.train.optim import OptimConfig, build_optimizer
from vipra_jax.train.pretrain_objective import PretrainWeights, make_loss_fn, pretrain_losses, total_loss
from vipra_jax.train.state import init_state, make_train_step

T = TransformerShape(width=32, depth=2, heads=4, kv_heads=2, mlp_dim=64)
BASE = VideoModelShape(
    T, "bpe", 40, text_len=6, image_codes=16, image_tokens=9, latent_codes=8, codes_per_transition=4, latent_chunk=14
)


def batch(shape: VideoModelShape, b: int = 2, seed: int = 0) -> TokenBatch:
    r = np.random.default_rng(seed)
    ids = r.integers(3, max(shape.text_vocab, 4), (b, shape.text_len)).astype(np.int32)
    features = r.normal(size=(b, shape.text_len, 384)).astype(np.float32)
    out = {
        "text_valid": np.ones((b, shape.text_len), bool),
        "frames": r.integers(0, shape.image_codes, (b, 2, shape.image_tokens)).astype(np.int32),
        "future": r.integers(0, shape.image_codes, (b, shape.image_tokens)).astype(np.int32),
        "latents": r.integers(0, shape.latent_codes, (b, 14, shape.codes_per_transition)).astype(np.int32),
    }
    if shape.text_encoder == "bpe":
        out["text_ids"] = ids
    else:
        out["text_features"] = features
    out["text_valid"][:, -2:] = False
    return jax.tree.map(jnp.asarray, TokenBatch.from_dict(out))


def _with(b: TokenBatch, **obs) -> TokenBatch:
    return b.replace(obs=b.obs.replace(**obs))


def test_the_spec_describes_the_pretraining_batch():
    spec = BASE.inputs_spec(2)
    b = batch(BASE)
    check(b.replace(latents=b.latents[:, :14]), spec)
    assert spec.obs.text.ids.shape == (2, 6) and spec.obs.text.features is None and spec.obs.future.shape == (2, 9)
    minilm = dataclasses.replace(BASE, text_encoder="minilm", future_frame=False, latent_actions=False).inputs_spec(1)
    assert minilm.obs.text.features.shape == (1, 6, 384) and minilm.obs.future is None and minilm.latents is None


def test_layout_is_the_official_order():
    spans = BASE.spans()
    assert list(spans) == ["text", "frame_prev", "frame", "future", "latents"]
    assert spans["frame_prev"] == (6, 10) and spans["frame"] == (16, 10) and spans["future"] == (26, 10)
    assert spans["latents"] == (36, 14 * 5) and BASE.seq_len == 106


@pytest.mark.parametrize(
    ("switch", "removed_tokens", "removed_term"),
    [
        ({"future_frame": False}, 10, "ce/future"),  # -SP2: N codes + <eov>
        ({"latent_actions": False}, 70, "ce/latents"),  # -LA: 14 x (4 codes + <sep>)
        ({"latent_chunk": 1}, 65, None),  # -AC: one transition instead of 14, same loss terms
    ],
)
def test_each_ablation_removes_exactly_its_tokens_and_loss_term(switch, removed_tokens, removed_term):
    shape = dataclasses.replace(BASE, **switch)
    assert BASE.seq_len - shape.seq_len == removed_tokens
    full = pretrain_losses(VideoModel(BASE, rngs=nnx.Rngs(0)), batch(BASE))
    ablated = pretrain_losses(VideoModel(shape, rngs=nnx.Rngs(0)), batch(shape))
    expected = set(full) - ({removed_term, removed_term.replace("ce/", "acc/")} if removed_term else set())
    assert set(ablated) == expected
    logits = VideoModel(shape, rngs=nnx.Rngs(0))(batch(shape))
    if "latents" in logits:
        assert logits["latents"].shape == (2, shape.latent_chunk, 4, 9)


def test_later_segments_never_change_earlier_logits():
    model = VideoModel(BASE, rngs=nnx.Rngs(0))
    b = batch(BASE)
    base = model(b)
    moved = model(b.replace(latents=(b.latents + 3) % 8))
    for name in ("text", "frame", "future"):
        np.testing.assert_array_equal(np.asarray(moved[name]), np.asarray(base[name]))
    # the first latent code is predicted before any latent token is seen; every later one sees the moved codes
    np.testing.assert_array_equal(np.asarray(moved["latents"][:, 0, 0]), np.asarray(base["latents"][:, 0, 0]))
    assert float(jnp.abs(moved["latents"][:, 0, 1:] - base["latents"][:, 0, 1:]).min()) > 0
    moved = model(_with(b, future=(b.obs.future + 5) % 16))
    assert float(jnp.abs(moved["latents"] - base["latents"]).max()) > 0  # the chunk is conditioned on the future
    np.testing.assert_array_equal(np.asarray(moved["frame"]), np.asarray(base["frame"]))


def test_loss_weights_and_text_mask():
    model = VideoModel(BASE, rngs=nnx.Rngs(0))
    terms = pretrain_losses(model, batch(BASE))
    w = PretrainWeights()
    expect = 0.48 * terms["ce/latents"] + 0.48 * terms["ce/future"] + 0.02 * terms["ce/text"]
    np.testing.assert_allclose(float(total_loss(terms, w)), float(expect), rtol=1e-6)
    # the frame-t CE is reported, not trained on
    assert "ce/frame" in terms and float(total_loss({"ce/frame": terms["ce/frame"]}, w)) == 0.0
    # padded text positions carry no loss: changing their targets leaves the text CE unchanged
    b = batch(BASE)
    other = _with(b, text=b.obs.text.replace(ids=b.obs.text.ids.at[:, -2:].set(1)))
    np.testing.assert_allclose(float(pretrain_losses(model, other)["ce/text"]), float(terms["ce/text"]), rtol=1e-6)


def test_minilm_prefix_has_no_text_head_or_loss():
    shape = dataclasses.replace(BASE, text_encoder="minilm", text_vocab=0)
    model = VideoModel(shape, rngs=nnx.Rngs(0))
    assert not hasattr(model, "text_head")
    terms = pretrain_losses(model, batch(shape))
    assert "ce/text" not in terms and "ce/latents" in terms


def test_loss_falls_when_latents_follow_the_frames():
    """Latent codes that are a function of the frame tokens: the model learns the map."""
    shape = dataclasses.replace(BASE, latent_chunk=2)
    model = VideoModel(shape, rngs=nnx.Rngs(0))
    tx = build_optimizer(OptimConfig(lr=3e-3), nnx.state(model, nnx.Param))
    graphdef, state = init_state(model, tx, 0)
    step = jax.jit(make_train_step(graphdef, tx, make_loss_fn(PretrainWeights())))
    losses = []
    for i in range(40):
        b = batch(shape, b=8, seed=i)
        lat = jnp.broadcast_to((b.obs.frames[:, 1, :1] % 8)[:, :, None], (8, 14, 4)).astype(jnp.int32)
        state, m = step(state, _with(b, future=b.obs.frames[:, 1]).replace(latents=lat))
        losses.append(float(m["loss"]))
    assert np.mean(losses[-5:]) < 0.6 * np.mean(losses[:5]), losses


def test_paper_preset_builds_a_llama_2_7b_shaped_decoder_abstractly():
    from vipra_jax import config as C
    from vipra_jax.loaders.video_model import transformer_shape, video_shape

    cfg = C.preset("paper")
    t = transformer_shape(cfg)
    assert (t.width, t.depth, t.heads, t.mlp_dim, t.dim_head) == (4096, 32, 32, 11008, 128)
    assert abs(t.num_params() - 6.476e9) / 6.476e9 < 0.002  # LLaMA-2-7B without its 32000 x 4096 embeddings/head
    shape = video_shape(cfg, 32000, 8192, 196, 8, 16)
    abstract = nnx.eval_shape(lambda: VideoModel(shape, rngs=nnx.Rngs(0)))
    params = nnx.state(abstract, nnx.Param)
    assert params["transformer"]["layers"]["q_proj"]["kernel"].get_value().shape == (32, 4096, 4096)
    n = sum(int(np.prod(x.shape)) for x in jax.tree.leaves(params))
    assert 6.5e9 < n < 6.6e9  # + image (8194-token) embedding and head; MiniLM text is a 384 -> 4096 projection
    assert shape.seq_len == 128 + 3 * 197 + 14 * 17
