import math

import jax.numpy as jnp
import numpy as np
import pytest
from flax import nnx

from vipra_jax.models.vit import IMAGENET_MEAN, IMAGENET_STD, ViT, load_dinov2

DIM, DEPTH, HEADS, PATCH, REG = 32, 2, 4, 8, 2


def _dinov2_state_dict(grid, seed=0):
    """A random checkpoint in facebookresearch/dinov2's key layout and torch shapes."""
    rng = np.random.default_rng(seed)
    r = lambda *s: (0.05 * rng.standard_normal(s)).astype(np.float32)  # noqa: E731
    sd = {
        "cls_token": r(1, 1, DIM),
        "pos_embed": r(1, 1 + grid * grid, DIM),
        "register_tokens": r(1, REG, DIM),
        "mask_token": r(1, DIM),
        "patch_embed.proj.weight": r(DIM, 3, PATCH, PATCH),
        "patch_embed.proj.bias": r(DIM),
        "norm.weight": 1 + r(DIM),
        "norm.bias": r(DIM),
    }
    for i in range(DEPTH):
        p = f"blocks.{i}"
        sd |= {
            f"{p}.norm1.weight": 1 + r(DIM), f"{p}.norm1.bias": r(DIM),
            f"{p}.attn.qkv.weight": r(3 * DIM, DIM), f"{p}.attn.qkv.bias": r(3 * DIM),
            f"{p}.attn.proj.weight": r(DIM, DIM), f"{p}.attn.proj.bias": r(DIM),
            f"{p}.ls1.gamma": r(DIM), f"{p}.norm2.weight": 1 + r(DIM), f"{p}.norm2.bias": r(DIM),
            f"{p}.mlp.fc1.weight": r(4 * DIM, DIM), f"{p}.mlp.fc1.bias": r(4 * DIM),
            f"{p}.mlp.fc2.weight": r(DIM, 4 * DIM), f"{p}.mlp.fc2.bias": r(DIM),
            f"{p}.ls2.gamma": r(DIM),
        }  # fmt: skip
    return sd


def _reference_forward(sd, images):
    """DINOv2's forward written out in numpy on the torch-layout weights (patch tokens after the final norm)."""

    def ln(x, w, b):
        m, v = x.mean(-1, keepdims=True), x.var(-1, keepdims=True)
        return (x - m) / np.sqrt(v + 1e-6) * w + b

    x = (images - IMAGENET_MEAN) / IMAGENET_STD
    b, h, w, _ = x.shape
    g = h // PATCH
    patches = x.reshape(b, g, PATCH, g, PATCH, 3).transpose(0, 1, 3, 5, 2, 4).reshape(b, g * g, -1)
    tok = patches @ sd["patch_embed.proj.weight"].reshape(DIM, -1).T + sd["patch_embed.proj.bias"]
    tok = np.concatenate([np.repeat(sd["cls_token"], b, 0), tok], 1) + sd["pos_embed"]
    tok = np.concatenate([tok[:, :1], np.repeat(sd["register_tokens"], b, 0), tok[:, 1:]], 1)
    for i in range(DEPTH):
        p = f"blocks.{i}"
        y = ln(tok, sd[f"{p}.norm1.weight"], sd[f"{p}.norm1.bias"])
        qkv = (y @ sd[f"{p}.attn.qkv.weight"].T + sd[f"{p}.attn.qkv.bias"]).reshape(b, -1, 3, HEADS, DIM // HEADS)
        q, k, v = (qkv[:, :, j].transpose(0, 2, 1, 3) for j in range(3))
        att = q @ k.transpose(0, 1, 3, 2) / math.sqrt(DIM // HEADS)
        att = np.exp(att - att.max(-1, keepdims=True))
        att /= att.sum(-1, keepdims=True)
        y = (att @ v).transpose(0, 2, 1, 3).reshape(b, -1, DIM) @ sd[f"{p}.attn.proj.weight"].T
        tok = tok + sd[f"{p}.ls1.gamma"] * (y + sd[f"{p}.attn.proj.bias"])
        y = ln(tok, sd[f"{p}.norm2.weight"], sd[f"{p}.norm2.bias"])
        y = y @ sd[f"{p}.mlp.fc1.weight"].T + sd[f"{p}.mlp.fc1.bias"]
        y = 0.5 * y * (1 + np.vectorize(math.erf)(y / math.sqrt(2)))
        tok = tok + sd[f"{p}.ls2.gamma"] * (y @ sd[f"{p}.mlp.fc2.weight"].T + sd[f"{p}.mlp.fc2.bias"])
    return ln(tok, sd["norm.weight"], sd["norm.bias"])[:, 1 + REG :]


@pytest.mark.parametrize("fmt", ["npz", "safetensors"])
def test_dinov2_checkpoint_loads_and_matches_a_reference_forward(tmp_path, fmt):
    vit = ViT(32, PATCH, DIM, DEPTH, HEADS, registers=REG, rngs=nnx.Rngs(0))
    sd = _dinov2_state_dict(grid=4)
    path = tmp_path / f"dinov2.{fmt}"
    if fmt == "npz":
        np.savez(path, **sd)
    else:
        from safetensors.numpy import save_file

        save_file(sd, str(path))
    unused = load_dinov2(vit, path)
    assert unused == ["mask_token"]
    images = np.random.default_rng(1).uniform(size=(2, 32, 32, 3)).astype(np.float32)
    np.testing.assert_allclose(np.asarray(vit(jnp.asarray(images))), _reference_forward(sd, images), atol=2e-4)


def test_dinov2_position_embeddings_are_resized_and_mismatches_named(tmp_path):
    vit = ViT(32, PATCH, DIM, DEPTH, HEADS, registers=REG, rngs=nnx.Rngs(0))
    sd = _dinov2_state_dict(grid=8)  # trained at 64 px, used at 32 px: 8x8 -> 4x4 positions
    load_dinov2(vit, sd)
    assert vit.pos_embed.shape == (1, 17, DIM)
    np.testing.assert_array_equal(vit.pos_embed[...][0, 0], sd["pos_embed"][0, 0])  # the class token is kept
    wide = _dinov2_state_dict(grid=4) | {"blocks.0.attn.qkv.weight": np.zeros((3 * 48, 48), np.float32)}
    with pytest.raises(ValueError, match=r"blocks.0.attn.qkv.weight has shape \(48, 144\).*needs \(32, 96\)"):
        load_dinov2(vit, wide)
    deep = _dinov2_state_dict(grid=4) | {"blocks.2.norm1.weight": np.ones(DIM, np.float32)}
    with pytest.raises(ValueError, match="more blocks than the model"):
        load_dinov2(vit, deep)
    with pytest.raises(KeyError, match="missing 'norm.weight'"):
        load_dinov2(vit, {k: v for k, v in _dinov2_state_dict(grid=4).items() if k != "norm.weight"})
