"""Spatio-temporal transformer blocks over [B, T, N, D] token grids (the official LAQ's STTransformer).

Each block, in the official order: optional FiLM conditioning -> optional position generator (PEG: a depthwise
3x3x3 conv over (T, h, w), causal in time for the decoder; `time_padding` says how the clip's ends are padded along
time, docs/latent_actions.md) -> temporal attention with 1-D RoPE (bidirectional in the
encoder, causal in the decoder) -> spatial attention -> GEGLU feed-forward, each pre-norm with a residual.
Departure: the official spatial attention adds a SwinV2-style continuous position bias; here the patch embeddings
carry learned absolute positions instead (the ViT's and the decoder's).
"""

from __future__ import annotations

from typing import Literal

import jax.numpy as jnp
from flax import nnx
from jaxtyping import Array, Float

from vipra_jax.models.attention import AttentionImpl
from vipra_jax.models.layers import GEGLU, Attention, FiLM

TimePadding = Literal["zeros", "replicate", "none"]


def time_conv(
    features: int, time_padding: TimePadding, causal: bool, *, stride: int = 1, groups: int = 1, rngs: nnx.Rngs
) -> nnx.Module:
    """A conv with a 3x3 spatial kernel (spatial `stride`, 'SAME' padding) and a time extent of 3 whose ends are
    padded with zeros ("zeros", official: the first and last frames see zeros that the middle ones do not, so the
    output depends on the frame's place in the clip) or with copies of the end frames ("replicate": a still clip
    gives the same output at every frame); or a time extent of 1 ("none": nothing along time to pad). Causal pads
    time by (2, 0): frame t sees frames t-2..t."""
    strides = (1, stride, stride)
    if time_padding == "none":
        kernel, padding = (1, 3, 3), "SAME"
    elif time_padding == "zeros":
        kernel = (3, 3, 3)  # the official layouts: PEG's explicit padding, the code grid's 'SAME' at stride 2
        padding = ((2, 0) if causal else (1, 1), (1, 1), (1, 1)) if stride == 1 else "SAME"
    else:
        return _ReplicatePaddedConv(features, causal, stride, groups, rngs=rngs)
    return nnx.Conv(features, features, kernel, strides=strides, padding=padding, feature_group_count=groups, rngs=rngs)


class _ReplicatePaddedConv(nnx.Module):
    """3x3x3 conv whose time axis is padded with copies of the end frames."""

    def __init__(self, features: int, causal: bool, stride: int, groups: int, *, rngs: nnx.Rngs):
        self.time_pad = (2, 0) if causal else (1, 1)
        spatial = (1, 1) if stride == 1 else (0, 1)  # 'SAME' for a 3-kernel at stride 2 on an even grid
        self.conv = nnx.Conv(
            features,
            features,
            (3, 3, 3),
            strides=(1, stride, stride),
            padding=((0, 0), spatial, spatial),
            feature_group_count=groups,
            rngs=rngs,
        )

    def __call__(self, x: Float[Array, "B T h w D"]) -> Array:
        return self.conv(jnp.pad(x, ((0, 0), self.time_pad, (0, 0), (0, 0), (0, 0)), mode="edge"))


class PEG(nnx.Module):
    """Depthwise 3x3x3 conv position generator on the h x w grid tokens (extra tokens pass through)."""

    def __init__(self, dim: int, grid: int, causal: bool, time_padding: TimePadding = "zeros", *, rngs: nnx.Rngs):
        self.grid = grid
        self.conv = time_conv(dim, time_padding, causal, groups=dim, rngs=rngs)

    def __call__(self, x: Float[Array, "B T N D"]) -> Array:
        b, t, n, d = x.shape
        g = self.grid * self.grid
        grid = x[:, :, :g].reshape(b, t, self.grid, self.grid, d)
        return x.at[:, :, :g].add(self.conv(grid).reshape(b, t, g, d))


class STBlock(nnx.Module):
    def __init__(
        self,
        dim: int,
        heads: int,
        dim_head: int,
        *,
        grid: int,
        causal: bool,
        cond_dim: int | None = None,
        peg: bool = True,
        time_padding: TimePadding = "zeros",
        attention: AttentionImpl = "xla",
        rngs: nnx.Rngs,
    ):
        self.causal = causal
        self.film = FiLM(dim, cond_dim, rngs=rngs) if cond_dim else None
        self.peg = PEG(dim, grid, causal, time_padding, rngs=rngs) if peg else None
        self.norm_t = nnx.LayerNorm(dim, rngs=rngs)
        self.attn_t = Attention(dim, heads, dim_head, attention=attention, rngs=rngs)
        self.norm_s = nnx.LayerNorm(dim, rngs=rngs)
        self.attn_s = Attention(dim, heads, dim_head, attention=attention, rngs=rngs)
        self.norm_ff = nnx.LayerNorm(dim, rngs=rngs)
        self.ff = GEGLU(dim, 4, rngs=rngs)

    def __call__(self, x: Float[Array, "B T N D"], cond: Float[Array, "B T C"] | None = None) -> Array:
        b, t, n, d = x.shape
        if self.film is not None:
            x = self.film(x, cond)
        if self.peg is not None:
            x = self.peg(x)
        xt = x.transpose(0, 2, 1, 3).reshape(b * n, t, d)  # time is the sequence axis
        xt = xt + self.attn_t(self.norm_t(xt), causal=self.causal, use_rope=True)
        x = xt.reshape(b, n, t, d).transpose(0, 2, 1, 3)
        xs = x.reshape(b * t, n, d)
        xs = xs + self.attn_s(self.norm_s(xs))
        x = xs.reshape(b, t, n, d)
        return x + self.ff(self.norm_ff(x))


class STTransformer(nnx.Module):
    def __init__(
        self,
        depth: int,
        dim: int,
        heads: int,
        dim_head: int,
        *,
        grid: int,
        causal: bool,
        cond_dim: int | None = None,
        peg: bool = True,
        time_padding: TimePadding = "zeros",
        attention: AttentionImpl = "xla",
        rngs: nnx.Rngs,
    ):
        self.blocks = nnx.List(
            [
                STBlock(
                    dim,
                    heads,
                    dim_head,
                    grid=grid,
                    causal=causal,
                    cond_dim=cond_dim,
                    peg=peg,
                    time_padding=time_padding,
                    attention=attention,
                    rngs=rngs,
                )
                for _ in range(depth)
            ]
        )
        self.norm = nnx.LayerNorm(dim, rngs=rngs)

    def __call__(self, x: Float[Array, "B T N D"], cond: Float[Array, "B T C"] | None = None) -> Array:
        for block in self.blocks:
            x = block(x, cond)
        return self.norm(x)
