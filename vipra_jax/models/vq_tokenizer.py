"""Image tokenizer: a convolutional autoencoder with finite scalar quantisation (FSQ, Mentzer et al. 2023).

No pretrained image VQ model can be had offline (docs/sources.md §6), so the tokenizer is trained in-project.
FSQ instead of a learned VQ codebook: each of the `len(levels)` latent channels is bounded by tanh and rounded to
`levels[i]` values (straight-through), so the implicit codebook of prod(levels) codes cannot collapse and needs no
commitment loss, EMA or dead-code resets -- provided the latents stay inside tanh's working range: the encoder
ends in GroupNorm + SiLU before its 1x1 projection (as VQGAN's does), because without it the latents drifted to
|z| ~ 35 within 20 steps, where tanh is flat, the straight-through gradient vanishes and nearly every token took one
code (docs/tokenizer.md). The encoder first folds `patch` x `patch` pixels into channels (space-to-depth; the
decoder unfolds its output the same way), then halves the resolution `log2(downsample / patch)` times with strided
3x3 convs; the decoder doubles it with conv + depth-to-space (pixel shuffle), since XLA:CPU's ConvTranspose backward
is ~6x slower (docs/sources.md §6). Frames in [0, 1]; the decoder output is clipped to [0, 1] only when
detokenizing for display.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass

import jax
import jax.numpy as jnp
import numpy as np
from flax import nnx
from jaxtyping import Array, Float, Int

from vipra_jax.architecture import TokenizerModelConfig
from vipra_jax.fields import AtLeast1, check_fields


@dataclass(frozen=True)
class TokenizerShape(TokenizerModelConfig):
    """The `tokenizer.model` part (`vipra_jax.architecture`, where each field is declared) plus the frame size."""

    image_size: AtLeast1 = 64  # data.image_size

    def __post_init__(self) -> None:
        object.__setattr__(self, "levels", tuple(self.levels))  # JSON gives a list; a shape is hashable
        if self.downsample < 1 or self.downsample & (self.downsample - 1):
            raise ValueError(f"tokenizer: downsample must be a power of 2, got {self.downsample}")
        if self.patch < 1 or self.patch & (self.patch - 1) or self.downsample % self.patch:
            raise ValueError(
                f"tokenizer: patch must be a power of 2 that divides downsample ({self.downsample}), got {self.patch}"
            )
        if self.image_size % self.downsample:
            raise ValueError(
                f"tokenizer: image_size {self.image_size} is not divisible by downsample {self.downsample}"
            )
        if not self.levels:
            raise ValueError("tokenizer.model.levels: expected at least one FSQ level")
        check_fields(self, "tokenizer.model")

    def to_json(self) -> bytes:
        """`tokenizer.json`, the shape file of a `tokenizer` artifact (and of the `image_tokens` made with it)."""
        return json.dumps({**self.__dict__, "levels": list(self.levels)}, indent=1, sort_keys=True).encode()

    @classmethod
    def from_json(cls, text: str) -> TokenizerShape:
        return cls(**json.loads(text))

    @property
    def grid(self) -> int:
        return self.image_size // self.downsample

    @property
    def tokens_per_frame(self) -> int:
        return self.grid**2

    @property
    def codebook_size(self) -> int:
        return math.prod(self.levels)


class FSQ:
    """Finite scalar quantisation over the last axis (the reference implementation's bound/round/index maps)."""

    def __init__(self, levels: tuple[int, ...]):
        self.levels = np.asarray(levels, np.int64)
        self.basis = np.concatenate([[1], np.cumprod(self.levels[:-1])]).astype(np.int64)
        self.half_width = (self.levels // 2).astype(np.float32)

    def bound(self, z: Array, eps: float = 1e-3) -> Array:
        half_l = (self.levels - 1) * (1 - eps) / 2
        offset = np.where(self.levels % 2 == 0, 0.5, 0.0)
        shift = np.tan(offset / half_l)  # the reference's tan (arctanh would be NaN for 2 levels)
        return jnp.tanh(z + shift) * half_l - offset

    def quantize(self, z: Float[Array, "... C"]) -> Float[Array, "... C"]:
        """Codes scaled to [-1, 1], with straight-through gradients."""
        b = self.bound(z)
        q = b + jax.lax.stop_gradient(jnp.round(b) - b)
        return q / self.half_width

    def codes_to_indices(self, q: Float[Array, "... C"]) -> Int[Array, "..."]:
        digits = jnp.round(q * self.half_width + self.half_width).astype(jnp.int32)
        return jnp.sum(digits * self.basis.astype(np.int32), axis=-1)

    def indices_to_codes(self, idx: Int[Array, "..."]) -> Float[Array, "... C"]:
        digits = (idx[..., None] // self.basis.astype(np.int32)) % self.levels.astype(np.int32)
        return (digits.astype(jnp.float32) - self.half_width) / self.half_width


class ResBlock(nnx.Module):
    def __init__(self, ch: int, *, rngs: nnx.Rngs):
        groups = math.gcd(ch, 8)
        self.norm1 = nnx.GroupNorm(ch, num_groups=groups, rngs=rngs)
        self.conv1 = nnx.Conv(ch, ch, (3, 3), rngs=rngs)
        self.norm2 = nnx.GroupNorm(ch, num_groups=groups, rngs=rngs)
        self.conv2 = nnx.Conv(ch, ch, (3, 3), rngs=rngs)

    def __call__(self, x):
        h = self.conv1(jax.nn.silu(self.norm1(x)))
        return x + self.conv2(jax.nn.silu(self.norm2(h)))


def space_to_depth(x: Float[Array, "B H W C"], r: int) -> Float[Array, "B Hr Wr Cr"]:
    """The inverse of `depth_to_space`: each r x r block of pixels becomes r*r*C channels."""
    b, h, w, c = x.shape
    x = x.reshape(b, h // r, r, w // r, r, c).transpose(0, 1, 3, 2, 4, 5)
    return x.reshape(b, h // r, w // r, r * r * c)


def depth_to_space(x: Float[Array, "B H W C"], r: int) -> Float[Array, "B Hr Wr Cr"]:
    b, h, w, c = x.shape
    x = x.reshape(b, h, w, r, r, c // (r * r)).transpose(0, 1, 3, 2, 4, 5)
    return x.reshape(b, h * r, w * r, c // (r * r))


class VQTokenizer(nnx.Module):
    def __init__(self, shape: TokenizerShape, *, rngs: nnx.Rngs):
        self.shape = shape
        self.fsq = FSQ(shape.levels)
        ch, n_lat, p = shape.channels, len(shape.levels), shape.patch
        n_down = int(math.log2(shape.downsample // p))
        self.stem = nnx.Conv(3 * p * p, ch, (3, 3), rngs=rngs)
        self.enc_blocks = nnx.List(
            [nnx.List([ResBlock(ch, rngs=rngs) for _ in range(shape.res_blocks)]) for _ in range(n_down + 1)]
        )
        self.downs = nnx.List([nnx.Conv(ch, ch, (3, 3), strides=(2, 2), rngs=rngs) for _ in range(n_down)])
        self.latent_norm = nnx.GroupNorm(ch, num_groups=math.gcd(ch, 8), rngs=rngs)
        self.to_latent = nnx.Conv(ch, n_lat, (1, 1), rngs=rngs)
        self.from_latent = nnx.Conv(n_lat, ch, (3, 3), rngs=rngs)
        self.dec_blocks = nnx.List(
            [nnx.List([ResBlock(ch, rngs=rngs) for _ in range(shape.res_blocks)]) for _ in range(n_down + 1)]
        )
        self.ups = nnx.List([nnx.Conv(ch, 4 * ch, (3, 3), rngs=rngs) for _ in range(n_down)])
        self.out_norm = nnx.GroupNorm(ch, num_groups=math.gcd(ch, 8), rngs=rngs)
        self.to_pixels = nnx.Conv(ch, 3 * p * p, (3, 3), rngs=rngs)

    def encode(self, frames: Float[Array, "B H W 3"]) -> Float[Array, "B h w C"]:
        """Continuous latents (before quantisation) of frames in [0, 1]."""
        x = frames * 2 - 1
        x = self.stem(space_to_depth(x, self.shape.patch) if self.shape.patch > 1 else x)
        for i, blocks in enumerate(self.enc_blocks):
            for blk in blocks:
                x = blk(x)
            if i < len(self.downs):
                x = self.downs[i](x)
        return self.to_latent(jax.nn.silu(self.latent_norm(x)))

    def decode(self, codes: Float[Array, "B h w C"]) -> Float[Array, "B H W 3"]:
        x = self.from_latent(codes)
        for i, blocks in enumerate(self.dec_blocks):
            for blk in blocks:
                x = blk(x)
            if i < len(self.ups):
                x = depth_to_space(self.ups[i](x), 2)
        x = self.to_pixels(jax.nn.silu(self.out_norm(x)))
        if self.shape.patch > 1:
            x = depth_to_space(x, self.shape.patch)
        return (x + 1) / 2

    def __call__(self, frames: Float[Array, "B H W 3"]) -> tuple[Float[Array, "B H W 3"], Int[Array, "B h w"]]:
        q = self.fsq.quantize(self.encode(frames))
        return self.decode(q), self.fsq.codes_to_indices(q)

    def tokenize(self, frames: Float[Array, "B H W 3"]) -> Int[Array, "B h w"]:
        return self.fsq.codes_to_indices(self.fsq.quantize(self.encode(frames)))

    def detokenize(self, tokens: Int[Array, "B h w"]) -> Float[Array, "B H W 3"]:
        """Frames in [0, 1] from token grids (the decode path for predicted future frames)."""
        return jnp.clip(self.decode(self.fsq.indices_to_codes(tokens)), 0.0, 1.0)


def psnr(a: Float[Array, "..."], b: Float[Array, "..."]) -> Float[Array, ""]:
    """Peak signal-to-noise ratio in dB of images in [0, 1] (over the whole batch)."""
    mse = jnp.mean((jnp.clip(a, 0, 1) - b) ** 2)
    return -10.0 * jnp.log10(jnp.maximum(mse, 1e-10))
