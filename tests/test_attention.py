"""The attention kernels (vipra_jax.models.attention): every mask the models use against the written-out formula,
in float32 and bf16, GQA, a fully masked row, cuDNN's fallback rule, and the models run with each kernel."""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from flax import nnx

from vipra_jax import config as C
from vipra_jax.loaders.lam import lam_shape
from vipra_jax.loaders.policy import make_head
from vipra_jax.loaders.video_model import transformer_shape
from vipra_jax.models.attention import attend, cudnn_fallback, on_even_lengths, reference_attention
from vipra_jax.models.batch import Observation
from vipra_jax.models.st_transformer import STTransformer
from vipra_jax.models.transformer import Transformer, TransformerShape, attention_mask
from vipra_jax.models.video_action_head import ActionShape
from vipra_jax.models.video_model import VideoModelShape

B, N, K, H = 2, 4, 2, 16  # GQA: 4 query heads over 2 key/value heads
TOL = {"float32": 2e-5, "bfloat16": 3e-2}


def _qkv(t, s, dtype, seed=0):
    kq, kk, kv = jax.random.split(jax.random.key(seed), 3)
    q = jax.random.normal(kq, (B, t, N, H)).astype(dtype)
    return q, jax.random.normal(kk, (B, s, K, H)).astype(dtype), jax.random.normal(kv, (B, s, K, H)).astype(dtype)


def _masks() -> dict[str, tuple[int, int, np.ndarray | None, bool]]:
    """name -> (T, S, mask [B, 1, T, S] or None, causal): the masks the transformer and the policy build."""
    t = 10
    tril = np.tril(np.ones((t, t), bool))
    prefix_lm = tril.copy()
    prefix_lm[6:, 6:] = True  # [context causal | a bidirectional action block of 4] (policy training_mask)
    p, k = 12, 5  # actions against a cached prefix of 12 (policy suffix): the prefix, then their own block
    suffix_causal = np.concatenate([np.ones((k, p), bool), np.tril(np.ones((k, k), bool))], axis=1)
    suffix_bidir = np.ones((k, p + k), bool)
    valid = jnp.array([[True] * 7 + [False] * 3, [True] * 10])  # example 0 padded after 7 tokens
    padding = np.asarray(attention_mask(valid, jnp.ones((B, t), bool)))  # causal and padded: rows 7..9 see nothing
    bcast = lambda m: np.broadcast_to(m, (B, 1, *m.shape))  # noqa: E731
    return {
        "causal": (t, t, None, True),
        "causal_as_mask": (t, t, bcast(tril), False),
        "prefix_causal": (t, t, bcast(prefix_lm), False),
        "suffix_causal": (k, p + k, bcast(suffix_causal), False),
        "suffix_bidirectional": (k, p + k, bcast(suffix_bidir), False),
        "padding": (t, t, padding[:, None], False),
        "none": (t, t, None, False),
    }


@pytest.mark.parametrize("dtype", ["float32", "bfloat16"])
@pytest.mark.parametrize("name", list(_masks()))
@pytest.mark.parametrize("implementation", ["xla", "cudnn"])
def test_every_mask_matches_the_written_out_formula(name, dtype, implementation):
    t, s, mask, causal = _masks()[name]
    q, k, v = _qkv(t, s, jnp.dtype(dtype))
    m = None if mask is None else jnp.asarray(mask)
    out = attend(q, k, v, m, causal, implementation)
    assert out.shape == (B, t, N, H) and out.dtype == q.dtype
    ref = reference_attention(q, k, v, m, causal)
    np.testing.assert_allclose(np.asarray(out, np.float32), np.asarray(ref), atol=TOL[dtype], rtol=TOL[dtype])
    # the additive-bias form cuDNN receives a mask in (0 / a large negative, in the inputs' dtype) gives the same
    if m is not None:
        neg = jnp.asarray(-0.7 * float(jnp.finfo(q.dtype).max), q.dtype)
        bias = jnp.where(m, jnp.asarray(0, q.dtype), neg)
        biased = jax.nn.dot_product_attention(q, k, v, bias=bias)
        np.testing.assert_allclose(np.asarray(biased, np.float32), np.asarray(ref), atol=TOL[dtype], rtol=TOL[dtype])
    # masks matter: the unmasked result differs wherever a key was hidden
    if mask is not None and not mask.all():
        free = reference_attention(q, k, v)
        assert float(jnp.abs(free - ref).max()) > 1e-2


def test_the_default_kernel_is_the_call_the_models_always_made():
    """ "xla" is `jax.nn.dot_product_attention` with no implementation named, bit for bit (artifacts' numerics)."""
    for t, s, mask, causal in _masks().values():
        q, k, v = _qkv(t, s, jnp.float32, seed=3)
        m = None if mask is None else jnp.asarray(mask)
        old = jax.nn.dot_product_attention(q, k, v, mask=m, is_causal=causal)
        np.testing.assert_array_equal(np.asarray(attend(q, k, v, m, causal)), np.asarray(old))


def test_a_fully_masked_row_is_the_mean_of_the_values():
    t, s, mask, _ = _masks()["padding"]
    for dtype in ("float32", "bfloat16"):
        q, k, v = _qkv(t, s, jnp.dtype(dtype))
        out = np.asarray(attend(q, k, v, jnp.asarray(mask)), np.float32)
        assert np.isfinite(out).all()
        mean = np.asarray(jnp.repeat(v.astype(jnp.float32), N // K, axis=2).mean(axis=1))  # [B, N, H]
        np.testing.assert_allclose(out[0, 7:], np.broadcast_to(mean[0], (3, N, H)), atol=TOL[dtype])


def test_cudnn_fallback_rule():
    bf16, f32 = jnp.bfloat16, jnp.float32
    assert cudnn_fallback((1, 8, 4, 64), 8, bf16, True, on_cuda=False) == "not a CUDA backend"
    assert cudnn_fallback((1, 8, 4, 64), 8, bf16, False) == "not a CUDA backend"  # this machine: CPU
    assert cudnn_fallback((1, 8, 4, 64), 8, bf16, True, on_cuda=True) == ""
    # odd lengths: padded to even ones by `on_even_lengths`, not a fallback
    assert cudnn_fallback((1, 7, 4, 64), 7, bf16, False, on_cuda=True) == ""
    assert cudnn_fallback((1, 7, 4, 64), 19, bf16, True, on_cuda=True) == ""
    assert "float32" in cudnn_fallback((1, 8, 4, 64), 8, f32, False, on_cuda=True)
    assert "head_dim 12" in cudnn_fallback((1, 8, 4, 12), 8, bf16, False, on_cuda=True)
    assert cudnn_fallback((1, 8, 4, 256), 8, bf16, False, on_cuda=True) == ""
    assert "<= 128" in cudnn_fallback((1, 8, 4, 256), 8, bf16, False, on_cuda=True, hopper=False)
    with pytest.raises(ValueError, match="attention: implementation must be one of"):
        attend(*_qkv(4, 4, jnp.float32), implementation="flash")


def test_config_key_reaches_the_shapes_and_is_validated():
    tiny = C.preset("tiny")
    assert transformer_shape(tiny).attention == "xla" and lam_shape(tiny).attention == "xla"
    for name in ("tiny", "cpu", "small", "paper"):
        assert C.preset(name).pretrain.model.attention == "xla"
    cfg = C.override(tiny, {"pretrain.model.attention": "cudnn", "latent.model.attention": "cudnn"})
    assert transformer_shape(cfg).attention == "cudnn" and lam_shape(cfg).attention == "cudnn"
    with pytest.raises(C.ConfigError, match="pretrain.model.attention"):
        C.override(tiny, {"pretrain.model.attention": "flash"})
    with pytest.raises(ValueError, match="transformer: attention must be one of"):
        TransformerShape(width=32, depth=1, heads=4, kv_heads=2, mlp_dim=8, attention="flash")


SHAPE = TransformerShape(width=32, depth=2, heads=4, kv_heads=2, mlp_dim=64)


@pytest.mark.parametrize("dtype", ["float32", "bfloat16"])
def test_transformer_cache_and_kernels_agree(dtype):
    x = jax.random.normal(jax.random.key(0), (2, 12, 32))
    pos = jnp.broadcast_to(jnp.arange(12), (2, 12))
    outs = {}
    for impl in ("xla", "cudnn"):
        model = Transformer(dataclasses.replace(SHAPE, dtype=dtype, attention=impl), rngs=nnx.Rngs(0))
        full, _ = model(x, pos)
        _, cache = model(x[:, :8], pos[:, :8])
        mask = jnp.broadcast_to(jnp.tril(jnp.ones((12, 12), bool))[8:], (2, 4, 12))
        tail, _ = model(x[:, 8:], pos[:, 8:], mask, prefix=cache)
        np.testing.assert_allclose(
            np.asarray(tail, np.float32), np.asarray(full[:, 8:], np.float32), atol=TOL[dtype] * 5
        )
        outs[impl] = np.asarray(full, np.float32)
    np.testing.assert_array_equal(outs["xla"], outs["cudnn"])  # CPU: cuDNN's call falls back to the same kernel


@pytest.mark.parametrize("attention", ["causal", "bidirectional"])
def test_policy_cached_and_uncached_euler_agree_with_each_kernel(attention):
    t = dataclasses.replace(SHAPE, attention="cudnn")
    video = VideoModelShape(
        t,
        "minilm",
        0,
        text_len=6,
        image_codes=16,
        image_tokens=9,
        latent_codes=8,
        codes_per_transition=4,
        latent_chunk=14,
    )
    model = make_head(video, ActionShape(action_attention=attention), rngs=nnx.Rngs(0))
    r = np.random.default_rng(0)
    obs = Observation.from_dict(
        {
            "text_features": r.normal(size=(2, 6, 384)).astype(np.float32),
            "text_valid": np.ones((2, 6), bool),
            "frames": r.integers(0, 16, (2, 2, 9)).astype(np.int32),
        }
    )
    obs = jax.tree.map(jnp.asarray, obs)
    key = jax.random.key(1)
    noise = jax.random.normal(key, (2, 14, 7))
    cached = jax.jit(lambda m, o, k: m.sample_actions(k, o))(model, obs, key)
    uncached = jax.jit(lambda m, o, n: m.integrate_uncached(o, n))(model, obs, noise)
    np.testing.assert_allclose(np.asarray(cached), np.asarray(uncached), atol=2e-5)
    assert float(jnp.abs(cached - noise).max()) > 1e-3


def test_st_transformer_kernels_agree():
    x = jax.random.normal(jax.random.key(0), (2, 4, 5, 16))  # 4 frames of a 2x2 grid + 1 extra token
    outs = [
        np.asarray(STTransformer(1, 16, 2, 8, grid=2, causal=causal, attention=impl, rngs=nnx.Rngs(0))(x))
        for causal in (False, True)
        for impl in ("xla", "cudnn")
    ]
    np.testing.assert_array_equal(outs[0], outs[1])
    np.testing.assert_array_equal(outs[2], outs[3])
    assert np.abs(outs[0] - outs[2]).max() > 1e-3  # causal in time changes the encoder's output


@pytest.mark.parametrize(
    ("t", "s", "masked", "causal"),
    [(7, 7, False, True), (7, 19, True, False), (8, 19, False, False), (7, 8, True, False), (9, 9, True, True)],
)
def test_odd_lengths_padded_to_even_give_the_same_attention_and_gradients(t, s, masked, causal):
    """What the cuDNN path runs: the kernel sees even lengths only, and every real query's output and every input's
    gradient equal the unpadded call's (here with XLA's kernel, so on the CPU)."""
    seen = []

    def xla(q, k, v, mask, causal):
        seen.append((q.shape[1], k.shape[1], None if mask is None else mask.shape[2:]))
        return jax.nn.dot_product_attention(q, k, v, mask=mask, is_causal=causal)

    rng = np.random.default_rng([t, s])
    q = jnp.asarray(rng.normal(size=(2, t, 4, 16)), jnp.float32)
    k, v = (jnp.asarray(rng.normal(size=(2, s, 2, 16)), jnp.float32) for _ in range(2))
    mask = jnp.asarray(rng.random((2, 1, t, s)) < 0.7).at[..., 0].set(True) if masked else None
    padded = on_even_lengths(xla)

    def loss(fn, q, k, v):
        out = fn(q, k, v, mask, causal)
        return (out * jnp.arange(out.size, dtype=out.dtype).reshape(out.shape) / out.size).sum(), out

    (_, want), gwant = jax.value_and_grad(lambda *a: loss(xla, *a), argnums=(0, 1, 2), has_aux=True)(q, k, v)
    seen.clear()
    (_, got), ggot = jax.value_and_grad(lambda *a: loss(padded, *a), argnums=(0, 1, 2), has_aux=True)(q, k, v)
    assert got.shape == (2, t, 4, 16)
    assert all(a % 2 == 0 and b % 2 == 0 for a, b, _ in seen), seen
    np.testing.assert_allclose(got, want, atol=1e-5)
    for g, w in zip(ggot, gwant, strict=True):
        assert g.shape == w.shape
        np.testing.assert_allclose(g, w, atol=1e-5)
