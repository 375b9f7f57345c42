"""The pixel encoder the visuomotor baseline and the token policies' `pixel_encoder resnet` share: a GroupNorm ResNet
pooled into spatial-softmax keypoints and the mean of its last feature map (Diffusion Policy's image encoder,
docs/sources.md §8; docs/baseline.md), and `PixelTokens`, which turns frames t-1 and t into a few transformer-width
tokens for the token policies' prefix (docs/differences.md, "The policy's pixel tokens")."""

from __future__ import annotations

from dataclasses import dataclass

import jax
import jax.numpy as jnp
from flax import nnx
from jaxtyping import Array, Float, UInt8


@dataclass(frozen=True)
class PixelEncoderShape:
    """The ResNet's layout: `widths` channels per stage (each stage after the first at half the size), `blocks`
    basic blocks per stage, `groups` GroupNorm groups, the stem's stride, `keypoints` spatial-softmax channels."""

    widths: tuple[int, ...] = (8, 16)
    blocks: int = 1
    groups: int = 4
    stem_stride: int = 1
    keypoints: int = 16

    @property
    def feature_dim(self) -> int:
        """Numbers per image: (x, y) of each keypoint and the mean of each last-stage channel."""
        return 2 * self.keypoints + self.widths[-1]

    @classmethod
    def of(cls, shape) -> PixelEncoderShape | None:
        """The layout a model shape's `pixel_*` fields name (`ActionShape`, `VideoModelShape`); None for
        `pixel_encoder` "none"."""
        if shape.pixel_encoder == "none":
            return None
        return cls(
            shape.pixel_widths, shape.pixel_blocks, shape.pixel_groups, shape.pixel_stem_stride, shape.pixel_keypoints
        )


class ResBlock(nnx.Module):
    """ResNet's basic block with GroupNorm (Diffusion Policy replaces BatchNorm so that EMA and small batches work)."""

    def __init__(self, cin: int, cout: int, stride: int, groups: int, *, rngs: nnx.Rngs):
        self.conv1 = nnx.Conv(cin, cout, (3, 3), strides=stride, use_bias=False, rngs=rngs)
        self.norm1 = nnx.GroupNorm(cout, num_groups=groups, rngs=rngs)
        self.conv2 = nnx.Conv(cout, cout, (3, 3), use_bias=False, rngs=rngs)
        self.norm2 = nnx.GroupNorm(cout, num_groups=groups, rngs=rngs)
        self.project = stride != 1 or cin != cout
        if self.project:
            self.skip = nnx.Conv(cin, cout, (1, 1), strides=stride, use_bias=False, rngs=rngs)
            self.skip_norm = nnx.GroupNorm(cout, num_groups=groups, rngs=rngs)

    def __call__(self, x: Float[Array, "N H W C"]) -> Float[Array, "N h w D"]:
        h = jax.nn.relu(self.norm1(self.conv1(x)))
        h = self.norm2(self.conv2(h))
        skip = self.skip_norm(self.skip(x)) if self.project else x
        return jax.nn.relu(h + skip)


def spatial_softmax(x: Float[Array, "N H W K"]) -> Float[Array, "N 2K"]:
    """Each channel's expected (x, y) position under the softmax of its map, coordinates in [-1, 1]."""
    n, h, w, k = x.shape
    p = jax.nn.softmax(x.reshape(n, h * w, k), axis=1)
    ys, xs = jnp.meshgrid(jnp.linspace(-1, 1, h), jnp.linspace(-1, 1, w), indexing="ij")
    grid = jnp.stack([xs.reshape(-1), ys.reshape(-1)], axis=-1)  # [HW, 2]
    return jnp.einsum("npk,pc->nkc", p, grid).reshape(n, 2 * k)


class ImageEncoder(nnx.Module):
    """Stem conv, `len(widths)` stages of `blocks` residual blocks, pooled into keypoints and the mean feature:
    [N, shape.feature_dim] per image."""

    def __init__(self, shape: PixelEncoderShape, *, rngs: nnx.Rngs):
        g, w0 = shape.groups, shape.widths[0]
        self.stem = nnx.Conv(3, w0, (3, 3), strides=shape.stem_stride, use_bias=False, rngs=rngs)
        self.stem_norm = nnx.GroupNorm(w0, num_groups=g, rngs=rngs)
        blocks, cin = [], w0
        for i, w in enumerate(shape.widths):
            for b in range(shape.blocks):
                blocks.append(ResBlock(cin, w, 2 if i > 0 and b == 0 else 1, g, rngs=rngs))
                cin = w
        self.blocks = nnx.List(blocks)
        self.keypoint_conv = nnx.Conv(cin, shape.keypoints, (1, 1), rngs=rngs)

    def __call__(self, x: Float[Array, "N H W 3"]) -> Float[Array, "N F"]:
        h = jax.nn.relu(self.stem_norm(self.stem(x)))
        for block in self.blocks:
            h = block(h)
        return jnp.concatenate([spatial_softmax(self.keypoint_conv(h)), h.mean(axis=(1, 2))], axis=-1)


class PixelTokens(nnx.Module):
    """Frames t-1, t (uint8) -> `tokens` embeddings of width `width`: both frames through one `ImageEncoder`, their
    features concatenated, then Linear, Mish, Linear to `tokens` x `width` (the baseline's observation MLP, widened
    to the prefix's tokens)."""

    def __init__(self, shape: PixelEncoderShape, tokens: int, width: int, *, rngs: nnx.Rngs):
        self.tokens, self.width = tokens, width
        self.encoder = ImageEncoder(shape, rngs=rngs)
        self.proj1 = nnx.Linear(2 * shape.feature_dim, width, rngs=rngs)
        self.proj2 = nnx.Linear(width, tokens * width, rngs=rngs)

    def __call__(self, images: UInt8[Array, "B 2 H W 3"]) -> Float[Array, "B T D"]:
        x = to_unit(images)
        b = x.shape[0]
        feature = self.encoder(x.reshape(b * 2, *x.shape[2:])).reshape(b, -1)
        return self.proj2(jax.nn.mish(self.proj1(feature))).reshape(b, self.tokens, self.width)


def to_unit(images: UInt8[Array, "B 2 H W 3"]) -> Float[Array, "B 2 H W 3"]:
    return images.astype(jnp.float32) / 255.0
