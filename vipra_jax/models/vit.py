"""A DINOv2-shaped ViT patch encoder (random init by default) and a loader for DINOv2 checkpoints.

Layout and names follow facebookresearch/dinov2 `vision_transformer.py`: a patch-embedding conv, a class token,
optional register tokens, learned position embeddings, pre-norm blocks with fused qkv attention, LayerScale and a
GELU MLP, a final LayerNorm (eps 1e-6). `load_dinov2` maps a checkpoint in that key layout (`patch_embed.proj.weight`,
`blocks.N.attn.qkv.weight`, `blocks.N.ls1.gamma`, ...; `.safetensors` or `.npz`) onto the module, resizing the
position embeddings when the patch grid differs. No DINOv2 weights can be downloaded here, so the loader is tested on
checkpoints the tests write in that layout.
"""

from __future__ import annotations

from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
from flax import nnx
from jaxtyping import Array, Float

from vipra_jax.models.layers import Attention

IMAGENET_MEAN = np.array([0.485, 0.456, 0.406], np.float32)
IMAGENET_STD = np.array([0.229, 0.224, 0.225], np.float32)


class ViTBlock(nnx.Module):
    def __init__(self, dim: int, heads: int, mlp_ratio: float, *, rngs: nnx.Rngs):
        self.norm1 = nnx.LayerNorm(dim, epsilon=1e-6, rngs=rngs)
        self.attn = Attention(dim, heads, dim // heads, rngs=rngs)
        self.ls1 = nnx.Param(jnp.ones((dim,)))
        self.norm2 = nnx.LayerNorm(dim, epsilon=1e-6, rngs=rngs)
        hidden = int(dim * mlp_ratio)
        self.fc1 = nnx.Linear(dim, hidden, rngs=rngs)
        self.fc2 = nnx.Linear(hidden, dim, rngs=rngs)
        self.ls2 = nnx.Param(jnp.ones((dim,)))

    def __call__(self, x):
        x = x + self.ls1[...] * self.attn(self.norm1(x))
        return x + self.ls2[...] * self.fc2(jax.nn.gelu(self.fc1(self.norm2(x)), approximate=False))


class ViT(nnx.Module):
    """Per-frame patch encoder: [B, H, W, 3] in [0, 1] -> patch tokens [B, (H/p)*(W/p), dim]."""

    def __init__(
        self,
        image_size: int,
        patch_size: int,
        dim: int,
        depth: int,
        heads: int,
        *,
        mlp_ratio: float = 4.0,
        registers: int = 0,
        rngs: nnx.Rngs,
    ):
        if image_size % patch_size:
            raise ValueError(f"ViT: image_size {image_size} is not a multiple of patch_size {patch_size}")
        self.grid = image_size // patch_size
        self.patch_embed = nnx.Conv(
            3, dim, (patch_size, patch_size), strides=(patch_size, patch_size), padding="VALID", rngs=rngs
        )
        init = nnx.initializers.truncated_normal(0.02)
        self.cls_token = nnx.Param(jnp.zeros((1, 1, dim)))
        self.pos_embed = nnx.Param(init(rngs.params(), (1, 1 + self.grid**2, dim)))
        self.register_tokens = nnx.Param(init(rngs.params(), (1, registers, dim))) if registers else None
        self.blocks = nnx.List([ViTBlock(dim, heads, mlp_ratio, rngs=rngs) for _ in range(depth)])
        self.norm = nnx.LayerNorm(dim, epsilon=1e-6, rngs=rngs)
        self.registers = registers

    def __call__(self, images: Float[Array, "B H W 3"]) -> Float[Array, "B N D"]:
        x = (images - IMAGENET_MEAN) / IMAGENET_STD
        x = self.patch_embed(x)
        b = x.shape[0]
        x = x.reshape(b, -1, x.shape[-1])
        cls = jnp.broadcast_to(self.cls_token[...], (b, 1, x.shape[-1]))
        x = jnp.concatenate([cls, x], axis=1) + self.pos_embed[...]
        if self.register_tokens is not None:
            regs = jnp.broadcast_to(self.register_tokens[...], (b, self.registers, x.shape[-1]))
            x = jnp.concatenate([x[:, :1], regs, x[:, 1:]], axis=1)
        for block in self.blocks:
            x = block(x)
        return self.norm(x)[:, 1 + self.registers :]


def read_checkpoint(path: str | Path) -> dict[str, np.ndarray]:
    """A flat {key: array} from `.safetensors` or `.npz` (torch `.pth` needs torch: convert it first)."""
    path = Path(path)
    if not path.exists():
        raise FileNotFoundError(f"checkpoint {path}: no such file")
    if path.suffix == ".safetensors":
        from safetensors.numpy import load_file  # noqa: PLC0415

        return load_file(str(path))
    if path.suffix == ".npz":
        with np.load(path) as z:
            return {k: z[k] for k in z.files}
    raise ValueError(f"checkpoint {path}: expected .safetensors or .npz (convert a torch .pth with safetensors first)")


def _resize_pos_embed(pe: np.ndarray, grid: int) -> np.ndarray:
    """[1, 1 + g*g, D] -> [1, 1 + grid*grid, D], bicubic over the patch grid (the class token is kept)."""
    cls, patches = pe[:, :1], pe[:, 1:]
    g = int(round(np.sqrt(patches.shape[1])))
    if g * g != patches.shape[1]:
        raise ValueError(f"pos_embed: {patches.shape[1]} patch positions do not form a square grid")
    if g == grid:
        return pe
    resized = jax.image.resize(patches.reshape(1, g, g, -1), (1, grid, grid, patches.shape[-1]), "bicubic")
    return np.concatenate([cls, np.asarray(resized).reshape(1, grid * grid, -1)], axis=1)


def load_dinov2(vit: ViT, checkpoint: str | Path | dict[str, np.ndarray]) -> list[str]:
    """Copy DINOv2 weights onto `vit` in place; returns the checkpoint keys left unused (e.g. `mask_token`).

    Refuses, naming the key, a checkpoint whose shapes do not match the module (other width, depth or patch size).
    """
    sd = dict(read_checkpoint(checkpoint) if not isinstance(checkpoint, dict) else checkpoint)
    sd = {k.removeprefix("module.").removeprefix("backbone."): v for k, v in sd.items()}
    used: set[str] = set()

    def take(key: str, shape: tuple[int, ...], transform=lambda a: a) -> jnp.ndarray:
        if key not in sd:
            raise KeyError(f"DINOv2 checkpoint: missing {key!r}")
        arr = transform(np.asarray(sd[key], np.float32))
        if arr.shape != shape:
            raise ValueError(f"DINOv2 checkpoint: {key} has shape {arr.shape} after mapping, the model needs {shape}")
        used.add(key)
        return jnp.asarray(arr)

    def linear(mod: nnx.Linear, prefix: str):
        mod.kernel[...] = take(f"{prefix}.weight", mod.kernel.shape, lambda a: a.T)
        mod.bias[...] = take(f"{prefix}.bias", mod.bias.shape)

    def norm(mod: nnx.LayerNorm, prefix: str):
        mod.scale[...] = take(f"{prefix}.weight", mod.scale.shape)
        mod.bias[...] = take(f"{prefix}.bias", mod.bias.shape)

    pe = vit.patch_embed
    pe.kernel[...] = take("patch_embed.proj.weight", pe.kernel.shape, lambda a: a.transpose(2, 3, 1, 0))
    pe.bias[...] = take("patch_embed.proj.bias", pe.bias.shape)
    vit.cls_token[...] = take("cls_token", vit.cls_token.shape)
    vit.pos_embed[...] = take("pos_embed", vit.pos_embed.shape, lambda a: _resize_pos_embed(a, vit.grid))
    if vit.register_tokens is not None:
        vit.register_tokens[...] = take("register_tokens", vit.register_tokens.shape)
    for i, blk in enumerate(vit.blocks):
        p = f"blocks.{i}"
        norm(blk.norm1, f"{p}.norm1")
        linear(blk.attn.qkv, f"{p}.attn.qkv")
        linear(blk.attn.proj, f"{p}.attn.proj")
        blk.ls1[...] = take(f"{p}.ls1.gamma", blk.ls1.shape)
        norm(blk.norm2, f"{p}.norm2")
        linear(blk.fc1, f"{p}.mlp.fc1")
        linear(blk.fc2, f"{p}.mlp.fc2")
        blk.ls2[...] = take(f"{p}.ls2.gamma", blk.ls2.shape)
    norm(vit.norm, "norm")
    extra = sorted(k for k in sd if k.startswith("blocks.") and k not in used)
    if extra:
        raise ValueError(f"DINOv2 checkpoint: has more blocks than the model ({extra[0]} unused)")
    return sorted(set(sd) - used)
