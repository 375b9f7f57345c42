"""A LLaMA-style decoder (RMSNorm, RoPE, SwiGLU, grouped-query attention) with block attention masks and a
functional KV cache.

Layers are stored stacked (every parameter has a leading `depth` axis), so the same weights run under
`lax.scan` (one compiled layer, `scan_layers=True`) or unrolled, and map one to one onto a Hugging Face LLaMA
checkpoint (`load_hf_llama`). Projections have no biases and keep HF's names (q/k/v/o, gate/up/down).

KV cache (openpi's functional form): a call returns the keys and values it computed, `KVCache(k, v)` each
[depth, B, T, kv_heads, head_dim], as a value. A later call given `prefix=` attends to that cache and to itself and
returns only its own keys and values: nothing is written back, so a prefix computed once serves every Euler step.

Masks: `attention_mask(valid, block_start)` builds the usual block masks from a per-token flag that starts a new
causal block (all True = causal, all False = bidirectional, a prefix of False then True = prefix-LM), as openpi's
`make_attn_mask`.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal, NamedTuple

import jax
import jax.numpy as jnp
from flax import nnx
from jaxtyping import Array, Bool, Float, Int

from vipra_jax.architecture import TransformerModelConfig
from vipra_jax.fields import check_fields
from vipra_jax.models.attention import IMPLEMENTATIONS, attend

Remat = Literal["none", "full", "dots"]
Dtype = Literal["float32", "bfloat16"]


@dataclass(frozen=True)
class TransformerShape(TransformerModelConfig):
    """The decoder's shape: `pretrain.model`'s decoder part (`vipra_jax.architecture`, where each field is declared)
    as it is. kv_heads = heads is multi-head attention, fewer grouped-query; dtype is the compute dtype (parameters
    stay float32); attention the kernel (vipra_jax.models.attention)."""

    def __post_init__(self) -> None:
        if self.attention not in IMPLEMENTATIONS:
            raise ValueError(f"transformer: attention must be one of {IMPLEMENTATIONS}, got {self.attention!r}")
        if self.heads % self.kv_heads:
            raise ValueError(f"transformer: heads ({self.heads}) must be a multiple of kv_heads ({self.kv_heads})")
        if not self.head_dim and self.width % self.heads:
            raise ValueError(f"transformer: width ({self.width}) is not divisible by heads ({self.heads})")
        if self.dim_head % 2:
            raise ValueError(f"transformer: head_dim must be even for RoPE, got {self.dim_head}")
        check_fields(self, "pretrain.model")  # the bounds its fields carry, for a shape read from model.json

    @property
    def dim_head(self) -> int:
        return self.head_dim or self.width // self.heads

    @property
    def compute_dtype(self):
        return jnp.bfloat16 if self.dtype == "bfloat16" else jnp.float32

    def num_params(self) -> int:
        d, h, kv, f = self.width, self.heads * self.dim_head, self.kv_heads * self.dim_head, self.mlp_dim
        return self.depth * (2 * d * h + 2 * d * kv + 3 * d * f + 2 * d) + d

    def flops_per_token(self, seq_len: int) -> float:
        """Training FLOPs per token (forward + backward = 3 x forward): 6 N for the matmuls plus attention scores."""
        attn = 12 * self.depth * self.heads * self.dim_head * seq_len / 2  # causal: half the score matrix
        return 6.0 * (self.num_params() - self.width * (2 * self.depth + 1)) + attn


class KVCache(NamedTuple):
    k: Float[Array, "L B T K D"]
    v: Float[Array, "L B T K D"]


def attention_mask(valid: Bool[Array, "B T"], block_start: Bool[Array, "B T"]) -> Bool[Array, "B T T"]:
    """Token i attends to token j iff both are valid and j's block started no later than i's."""
    cum = jnp.cumsum(block_start.astype(jnp.int32), axis=1)
    return (cum[:, None, :] <= cum[:, :, None]) & valid[:, None, :] & valid[:, :, None]


def rope(x: Float[Array, "B T H D"], positions: Int[Array, "B T"], theta: float) -> Float[Array, "B T H D"]:
    """Rotary embedding at explicit positions, rotate-half convention (as HF LLaMA)."""
    d = x.shape[-1]
    freqs = 1.0 / theta ** (jnp.arange(0, d, 2, dtype=jnp.float32) / d)
    angles = positions.astype(jnp.float32)[..., None] * freqs  # [B, T, D/2]
    cos, sin = jnp.cos(angles)[:, :, None], jnp.sin(angles)[:, :, None]
    x1, x2 = jnp.split(x.astype(jnp.float32), 2, axis=-1)
    return jnp.concatenate([x1 * cos - x2 * sin, x2 * cos + x1 * sin], axis=-1).astype(x.dtype)


class RMSNorm(nnx.Module):
    def __init__(self, dim: int, eps: float):
        self.eps = eps
        self.scale = nnx.Param(jnp.ones((dim,), jnp.float32))

    def __call__(self, x: Array) -> Array:
        x32 = x.astype(jnp.float32)
        y = x32 * jax.lax.rsqrt(jnp.mean(x32 * x32, axis=-1, keepdims=True) + self.eps)
        return (y * self.scale[...]).astype(x.dtype)


class Block(nnx.Module):
    """Pre-norm decoder block: x + Attn(RMSNorm(x)); x + SwiGLU(RMSNorm(x))."""

    def __init__(self, s: TransformerShape, *, rngs: nnx.Rngs):
        dt = s.compute_dtype

        def linear(i, o):
            return nnx.Linear(i, o, use_bias=False, dtype=dt, param_dtype=jnp.float32, rngs=rngs)

        self.attn_norm = RMSNorm(s.width, s.norm_eps)
        self.q_proj = linear(s.width, s.heads * s.dim_head)
        self.k_proj = linear(s.width, s.kv_heads * s.dim_head)
        self.v_proj = linear(s.width, s.kv_heads * s.dim_head)
        self.o_proj = linear(s.heads * s.dim_head, s.width)
        self.mlp_norm = RMSNorm(s.width, s.norm_eps)
        self.gate_proj = linear(s.width, s.mlp_dim)
        self.up_proj = linear(s.width, s.mlp_dim)
        self.down_proj = linear(s.mlp_dim, s.width)


def _block_forward(
    blk: Block,
    s: TransformerShape,
    x: Array,
    positions: Array,
    mask: Array | None,
    causal: bool,
    prefix: tuple[Array, Array] | None,
) -> tuple[Array, tuple[Array, Array]]:
    b, t, _ = x.shape
    h = blk.attn_norm(x)
    q = blk.q_proj(h).reshape(b, t, s.heads, s.dim_head)
    k = blk.k_proj(h).reshape(b, t, s.kv_heads, s.dim_head)
    v = blk.v_proj(h).reshape(b, t, s.kv_heads, s.dim_head)
    q, k = rope(q, positions, s.rope_theta), rope(k, positions, s.rope_theta)
    keys, values = k, v
    if prefix is not None:
        keys = jnp.concatenate([prefix[0].astype(k.dtype), k], axis=1)
        values = jnp.concatenate([prefix[1].astype(v.dtype), v], axis=1)
    attn_mask = None if mask is None else mask[:, None]  # [B, 1, Tq, Tk]
    out = attend(q, keys, values, attn_mask, causal and mask is None, s.attention)
    x = x + blk.o_proj(out.reshape(b, t, s.heads * s.dim_head))
    h = blk.mlp_norm(x)
    x = x + blk.down_proj(jax.nn.silu(blk.gate_proj(h)) * blk.up_proj(h))
    return x, (k, v)


_REMAT_POLICIES = {
    "full": jax.checkpoint_policies.nothing_saveable,
    "dots": jax.checkpoint_policies.dots_with_no_batch_dims_saveable,
}


class Transformer(nnx.Module):
    """The decoder stack over embeddings: `(x [B,T,D], positions) -> (normed hidden [B,T,D], KVCache)`."""

    def __init__(self, shape: TransformerShape, *, rngs: nnx.Rngs):
        self.shape = shape

        @nnx.vmap(in_axes=0, out_axes=0)
        def make(key):
            return Block(shape, rngs=nnx.Rngs(key))

        self.layers = make(jax.random.split(rngs.params(), shape.depth))
        self.final_norm = RMSNorm(shape.width, shape.norm_eps)

    def __call__(
        self,
        x: Float[Array, "B T D"],
        positions: Int[Array, "B T"],
        mask: Bool[Array, "B T S"] | None = None,
        *,
        prefix: KVCache | None = None,
    ) -> tuple[Float[Array, "B T D"], KVCache]:
        """`mask` [B, T, T] (or [B, T, Tp + T] with a prefix) says which keys each query sees; None = causal
        (without a prefix), which lets the fused attention kernels skip the mask."""
        s = self.shape
        if mask is None and prefix is not None:
            raise ValueError("transformer: a call with a prefix cache needs an explicit mask [B, T, Tp + T]")
        x = x.astype(s.compute_dtype)
        graphdef, stacked = nnx.split(self.layers)

        def layer(x, inputs):
            state, pre = inputs
            blk = nnx.merge(graphdef, state)
            return _block_forward(blk, s, x, positions, mask, True, pre)

        if s.remat != "none":
            layer = jax.checkpoint(layer, policy=_REMAT_POLICIES[s.remat])
        pre = None if prefix is None else (prefix.k, prefix.v)
        if s.scan_layers:
            x, (k, v) = jax.lax.scan(layer, x, (stacked, pre))
        else:
            ks, vs = [], []
            for i in range(s.depth):
                sl = jax.tree.map(lambda a, i=i: a[i], (stacked, pre))
                x, (ki, vi) = layer(x, sl)
                ks.append(ki)
                vs.append(vi)
            k, v = jnp.stack(ks), jnp.stack(vs)
        return self.final_norm(x), KVCache(k, v)


def extend_cache(cache: KVCache, new: KVCache) -> KVCache:
    """The cache of a prefix followed by `new` (autoregressive decoding appends each step's keys and values)."""
    return KVCache(jnp.concatenate([cache.k, new.k], axis=2), jnp.concatenate([cache.v, new.v], axis=2))
