"""Small shared layers: multi-head attention with optional 1-D RoPE, GEGLU/GELU feed-forwards, FiLM conditioning."""

from __future__ import annotations

import jax
import jax.numpy as jnp
from flax import nnx
from jaxtyping import Array, Float

from vipra_jax.models.attention import AttentionImpl, attend


def rope(x: Float[Array, "B T H D"], theta: float = 10_000.0) -> Float[Array, "B T H D"]:
    """Rotary position embedding over axis 1 (positions 0..T-1), rotate-half convention."""
    t, d = x.shape[1], x.shape[-1]
    freqs = 1.0 / theta ** (jnp.arange(0, d, 2, dtype=jnp.float32) / d)
    angles = jnp.arange(t, dtype=jnp.float32)[:, None] * freqs[None]  # [T, D/2]
    cos = jnp.cos(angles)[None, :, None].astype(x.dtype)
    sin = jnp.sin(angles)[None, :, None].astype(x.dtype)
    x1, x2 = jnp.split(x, 2, axis=-1)
    return jnp.concatenate([x1 * cos - x2 * sin, x2 * cos + x1 * sin], axis=-1)


class Attention(nnx.Module):
    """Multi-head self-attention over axis 1 of [B, T, D].

    One fused qkv projection, as DINOv2; the official LAQ projects q and kv separately (the same function).
    """

    def __init__(self, dim: int, heads: int, dim_head: int, *, attention: AttentionImpl = "xla", rngs: nnx.Rngs):
        self.heads, self.dim_head, self.attention = heads, dim_head, attention
        self.qkv = nnx.Linear(dim, 3 * heads * dim_head, rngs=rngs)
        self.proj = nnx.Linear(heads * dim_head, dim, rngs=rngs)

    def __call__(self, x: Float[Array, "B T D"], *, causal: bool = False, use_rope: bool = False) -> Array:
        b, t, _ = x.shape
        q, k, v = jnp.split(self.qkv(x).reshape(b, t, 3 * self.heads, self.dim_head), 3, axis=2)
        if use_rope:
            q, k = rope(q), rope(k)
        out = attend(q, k, v, causal=causal, implementation=self.attention)
        return self.proj(out.reshape(b, t, self.heads * self.dim_head))


class GEGLU(nnx.Module):
    """Feed-forward with a gated GELU (the official LAQ's FFN), hidden = mult * dim."""

    def __init__(self, dim: int, mult: int = 4, *, rngs: nnx.Rngs):
        self.up = nnx.Linear(dim, 2 * mult * dim, rngs=rngs)
        self.down = nnx.Linear(mult * dim, dim, rngs=rngs)

    def __call__(self, x):
        a, gate = jnp.split(self.up(x), 2, axis=-1)
        return self.down(jax.nn.gelu(gate) * a)


class FiLM(nnx.Module):
    """x + FFN(LN(x) * (1 + alpha) + beta), alpha and beta regressed from the condition and zero-initialised
    (the official ConditioningModule), so a fresh decoder starts unconditioned."""

    def __init__(self, dim: int, cond_dim: int, *, rngs: nnx.Rngs):
        self.norm = nnx.LayerNorm(dim, use_scale=False, use_bias=False, rngs=rngs)
        self.to_scale_shift = nnx.Linear(
            cond_dim, 2 * dim, kernel_init=nnx.initializers.zeros, bias_init=nnx.initializers.zeros, rngs=rngs
        )
        self.ff = GEGLU(dim, 2, rngs=rngs)

    def __call__(self, x: Float[Array, "B T N D"], cond: Float[Array, "B T C"]) -> Array:
        alpha, beta = jnp.split(self.to_scale_shift(cond)[:, :, None], 2, axis=-1)
        return x + self.ff(self.norm(x) * (1 + alpha) + beta)
