"""The LLaMA-style decoder: causality, block masks, the functional KV cache, layer scan/remat, the HF loader."""

from __future__ import annotations

import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from flax import nnx

from vipra_jax.models.hf_llama import CheckpointFormatError, load_hf_llama, save_hf_llama, transformer_to_hf
from vipra_jax.models.transformer import Transformer, TransformerShape, attention_mask, extend_cache

SHAPE = TransformerShape(width=32, depth=2, heads=4, kv_heads=2, mlp_dim=64)


def _model(shape=SHAPE, seed=0):
    return Transformer(shape, rngs=nnx.Rngs(seed))


def _inputs(b=2, t=12, d=32, seed=0):
    x = jax.random.normal(jax.random.key(seed), (b, t, d))
    return x, jnp.broadcast_to(jnp.arange(t), (b, t))


def test_perturbing_a_later_token_never_changes_an_earlier_output():
    model = _model()
    x, pos = _inputs()
    base, _ = model(x, pos)
    for j in (3, 7, 11):
        moved, _ = model(x.at[:, j].add(5.0), pos)
        np.testing.assert_array_equal(np.asarray(moved[:, :j]), np.asarray(base[:, :j]))
        assert float(jnp.abs(moved[:, j:] - base[:, j:]).max()) > 1e-3  # and later ones do change


def test_attention_mask_blocks():
    valid = jnp.array([[True, True, True, True, False]])
    start = jnp.array([[False, False, True, True, True]])  # a bidirectional prefix of 2, then causal
    m = np.asarray(attention_mask(valid, start)[0])
    expected = np.array(
        [
            [1, 1, 0, 0, 0],
            [1, 1, 0, 0, 0],
            [1, 1, 1, 0, 0],
            [1, 1, 1, 1, 0],
            [0, 0, 0, 0, 0],
        ],
        bool,
    )
    np.testing.assert_array_equal(m, expected)
    causal = attention_mask(jnp.ones((1, 4), bool), jnp.ones((1, 4), bool))[0]
    np.testing.assert_array_equal(np.asarray(causal), np.tril(np.ones((4, 4), bool)))


def test_explicit_causal_mask_equals_the_default():
    model = _model()
    x, pos = _inputs()
    mask = attention_mask(jnp.ones((2, 12), bool), jnp.ones((2, 12), bool))
    a, _ = model(x, pos)
    b, _ = model(x, pos, mask)
    np.testing.assert_allclose(np.asarray(a), np.asarray(b), atol=1e-5)


def test_prefix_cache_then_suffix_equals_the_full_pass():
    model = _model()
    x, pos = _inputs(t=12)
    full, kv = model(x, pos)
    _, prefix = model(x[:, :8], pos[:, :8])
    mask = jnp.broadcast_to(jnp.tril(jnp.ones((12, 12), bool))[8:], (2, 4, 12))
    suffix, own = model(x[:, 8:], pos[:, 8:], mask, prefix=prefix)
    np.testing.assert_allclose(np.asarray(suffix), np.asarray(full[:, 8:]), atol=1e-5)
    assert own.k.shape == (2, 2, 4, 2, 8)  # [L, B, T_suffix, kv_heads, head_dim]: only the suffix's own keys
    np.testing.assert_allclose(np.asarray(extend_cache(prefix, own).k), np.asarray(kv.k), atol=1e-5)
    # the cache is a value: a second suffix pass against the same prefix gives the same answer
    again, _ = model(x[:, 8:], pos[:, 8:], mask, prefix=prefix)
    np.testing.assert_array_equal(np.asarray(again), np.asarray(suffix))


def test_token_by_token_decoding_equals_the_full_pass():
    model = _model()
    x, pos = _inputs(b=1, t=6)
    full, _ = model(x, pos)
    out, cache = model(x[:, :1], pos[:, :1])
    rows = [out]
    for t in range(1, 6):
        y, new = model(x[:, t : t + 1], pos[:, t : t + 1], jnp.ones((1, 1, t + 1), bool), prefix=cache)
        cache = extend_cache(cache, new)
        rows.append(y)
    np.testing.assert_allclose(np.asarray(jnp.concatenate(rows, 1)), np.asarray(full), atol=1e-5)


@pytest.mark.parametrize("variant", [{"scan_layers": False}, {"remat": "full"}, {"remat": "dots"}])
def test_scan_unrolled_and_remat_agree(variant):
    import dataclasses

    ref = _model()
    other = _model(dataclasses.replace(SHAPE, **variant))
    x, pos = _inputs()
    np.testing.assert_allclose(np.asarray(other(x, pos)[0]), np.asarray(ref(x, pos)[0]), atol=1e-5)

    target = jax.random.normal(jax.random.key(9), x.shape)

    def loss(m):  # not sum(y**2): the final RMSNorm fixes that, leaving only rounding noise as gradient
        return jnp.sum(m(x, pos)[0] * target)

    g_ref = nnx.grad(loss)(ref)
    g_other = nnx.grad(loss)(other)
    for a, b in zip(jax.tree.leaves(g_ref), jax.tree.leaves(g_other), strict=True):
        scale = float(jnp.abs(a).max())  # float32 sums in another order: compare against the gradient's scale
        np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=0, atol=1e-4 * scale + 1e-7)


def test_bfloat16_compute_keeps_float32_params_and_tracks_float32():
    import dataclasses

    f32 = _model()
    bf16 = _model(dataclasses.replace(SHAPE, dtype="bfloat16"))
    assert all(p.dtype == jnp.float32 for p in jax.tree.leaves(nnx.state(bf16, nnx.Param)))
    x, pos = _inputs()
    y32, y16 = f32(x, pos)[0], bf16(x, pos)[0]
    assert y16.dtype == jnp.bfloat16
    assert float(jnp.abs(y16.astype(jnp.float32) - y32).mean()) < 0.05


def test_shape_validation():
    with pytest.raises(ValueError, match="multiple of kv_heads"):
        TransformerShape(width=32, depth=1, heads=4, kv_heads=3, mlp_dim=8)
    with pytest.raises(ValueError, match="not divisible by heads"):
        TransformerShape(width=30, depth=1, heads=4, kv_heads=4, mlp_dim=8)


# ---------------------------------------------------------------- Hugging Face LLaMA layout


def _numpy_llama(w: dict, ids: np.ndarray, cfg: dict) -> np.ndarray:
    """A straightforward numpy LLaMA forward (HF semantics: x @ W.T, rotate_half RoPE, repeat_kv, causal)."""
    d, nh, nkv = cfg["hidden_size"], cfg["num_attention_heads"], cfg["num_key_value_heads"]
    hd, eps, theta = d // nh, cfg["rms_norm_eps"], cfg["rope_theta"]

    def rms(x, g):
        return x / np.sqrt((x * x).mean(-1, keepdims=True) + eps) * g

    def rot(x):
        half = x.shape[-1] // 2
        return np.concatenate([-x[..., half:], x[..., :half]], -1)

    t = ids.shape[1]
    inv = 1.0 / theta ** (np.arange(0, hd, 2) / hd)
    ang = np.arange(t)[:, None] * inv[None]
    cos, sin = np.cos(np.concatenate([ang, ang], -1)), np.sin(np.concatenate([ang, ang], -1))
    x = w["model.embed_tokens.weight"][ids].astype(np.float64)
    for i in range(cfg["num_hidden_layers"]):
        p = f"model.layers.{i}."
        h = rms(x, w[p + "input_layernorm.weight"])
        q = (h @ w[p + "self_attn.q_proj.weight"].T).reshape(*h.shape[:2], nh, hd).transpose(0, 2, 1, 3)
        k = (h @ w[p + "self_attn.k_proj.weight"].T).reshape(*h.shape[:2], nkv, hd).transpose(0, 2, 1, 3)
        v = (h @ w[p + "self_attn.v_proj.weight"].T).reshape(*h.shape[:2], nkv, hd).transpose(0, 2, 1, 3)
        q, k = q * cos + rot(q) * sin, k * cos + rot(k) * sin
        k, v = np.repeat(k, nh // nkv, axis=1), np.repeat(v, nh // nkv, axis=1)
        s = q @ k.transpose(0, 1, 3, 2) / np.sqrt(hd) + np.triu(np.full((t, t), -np.inf), 1)
        a = np.exp(s - s.max(-1, keepdims=True))
        a /= a.sum(-1, keepdims=True)
        o = (a @ v).transpose(0, 2, 1, 3).reshape(*h.shape[:2], d)
        x = x + o @ w[p + "self_attn.o_proj.weight"].T
        h = rms(x, w[p + "post_attention_layernorm.weight"])
        gate = h @ w[p + "mlp.gate_proj.weight"].T
        x = x + ((gate / (1 + np.exp(-gate))) * (h @ w[p + "mlp.up_proj.weight"].T)) @ w[p + "mlp.down_proj.weight"].T
    return rms(x, w["model.norm.weight"]) @ w["lm_head.weight"].T


def _hf_checkpoint(tmp_path, shards):
    cfg = {
        "hidden_size": 32,
        "num_hidden_layers": 2,
        "num_attention_heads": 4,
        "num_key_value_heads": 2,
        "intermediate_size": 48,
        "rms_norm_eps": 1e-5,
        "rope_theta": 10_000.0,
        "vocab_size": 50,
    }
    r = np.random.default_rng(0)
    hd = 8
    w = {"model.embed_tokens.weight": r.normal(0, 1, (50, 32)), "lm_head.weight": r.normal(0, 0.2, (50, 32))}
    w["model.norm.weight"] = 1 + 0.1 * r.normal(size=32)
    for i in range(2):
        p = f"model.layers.{i}."
        w[p + "self_attn.q_proj.weight"] = r.normal(0, 0.2, (4 * hd, 32))
        w[p + "self_attn.k_proj.weight"] = r.normal(0, 0.2, (2 * hd, 32))
        w[p + "self_attn.v_proj.weight"] = r.normal(0, 0.2, (2 * hd, 32))
        w[p + "self_attn.o_proj.weight"] = r.normal(0, 0.2, (32, 4 * hd))
        w[p + "mlp.gate_proj.weight"] = r.normal(0, 0.2, (48, 32))
        w[p + "mlp.up_proj.weight"] = r.normal(0, 0.2, (48, 32))
        w[p + "mlp.down_proj.weight"] = r.normal(0, 0.2, (32, 48))
        w[p + "input_layernorm.weight"] = 1 + 0.1 * r.normal(size=32)
        w[p + "post_attention_layernorm.weight"] = 1 + 0.1 * r.normal(size=32)
    w = {k: v.astype(np.float32) for k, v in w.items()}
    save_hf_llama(tmp_path, w, shards=shards)
    (tmp_path / "config.json").write_text(json.dumps(cfg))
    return w, cfg


@pytest.mark.parametrize("shards", [1, 3])
def test_hf_llama_checkpoint_gives_the_numpy_reference_logits(tmp_path, shards):
    w, cfg = _hf_checkpoint(tmp_path, shards)
    if shards > 1:
        assert (tmp_path / "model.safetensors.index.json").exists()
    model = _model(TransformerShape(width=32, depth=2, heads=4, kv_heads=2, mlp_dim=48), seed=5)
    extras = load_hf_llama(model, tmp_path)
    ids = np.array([[3, 17, 4, 49, 0, 22, 8]])
    x = jnp.asarray(extras["embed_tokens"][ids])
    h, _ = model(x, jnp.broadcast_to(jnp.arange(7), (1, 7)))
    logits = np.asarray(h) @ extras["lm_head"].T
    np.testing.assert_allclose(logits, _numpy_llama(w, ids, cfg), rtol=1e-4, atol=1e-4)
    # and back: exporting the loaded decoder gives the checkpoint's tensors
    out = transformer_to_hf(model)
    for k, v in out.items():
        np.testing.assert_array_equal(v, w[k])


def test_hf_llama_refuses_a_mismatched_checkpoint(tmp_path):
    _hf_checkpoint(tmp_path, 1)
    wrong = _model(TransformerShape(width=32, depth=3, heads=4, kv_heads=2, mlp_dim=48))
    with pytest.raises(CheckpointFormatError, match="num_hidden_layers = 2, the model has 3"):
        load_hf_llama(wrong, tmp_path)
    (tmp_path / "config.json").unlink()
    with pytest.raises(CheckpointFormatError, match="lacks 'model.layers.2"):
        load_hf_llama(wrong, tmp_path)
    with pytest.raises(CheckpointFormatError, match="neither model.safetensors.index.json nor model.safetensors"):
        load_hf_llama(wrong, tmp_path / "nowhere")
