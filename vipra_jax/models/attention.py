"""Scaled dot-product attention with a choice of kernel: `attend(q, k, v, mask, causal, implementation)`.

Layout B T N H (queries) against B S K H (keys, values); K < N is grouped-query attention, which both kernels take
natively (no repeated keys). Masks: `causal` (T == S, no mask array: the fused kernel then skips the upper
triangle) or a boolean `mask` [B, 1|N, T, S] (True = attend), which covers prefix-causal, a suffix against a cached
prefix and padding.

- "xla": `jax.nn.dot_product_attention` with no implementation named, which is XLA's einsum-softmax-einsum on
  every backend (what the models always ran; the default, bit for bit).
- "cudnn": cuDNN's fused flash attention (`implementation="cudnn"`) where it can run, XLA's path elsewhere. A mask
  reaches the kernel as an additive bias (0 / a large negative), a causal call as the kernel's own causal mask.

`cudnn_fallback` states the rule (docs/design.md, "Attention kernels"): cuDNN runs only on a CUDA backend, with
bf16/fp16 inputs (an f32 model keeps XLA's path rather than being rounded to bf16 behind its back), a head dimension
that is a multiple of 8 and at most 256 on Hopper (128 before). cuDNN's backward pass refuses odd query or key lengths,
with a mask or without one (on an H200 a causal 1B pretraining step at 905 tokens raised "Unsupported sequence length Q
905, KV 905"), so `on_even_lengths` pads an odd length by one: a zero query row sliced off the output, a zero key that
the mask hides (for a causal call the extra key comes after every real query, which the causal mask already hides).
Every real query attends to exactly the keys it had, forward and backward. A fully masked query row gets the mean of the
values from XLA (every logit is replaced by the same large negative); cuDNN adds that large negative to logits that are
tiny beside it, so the row's logits should again be all equal in float32 and give the same mean (benchmarks/
attention_kernels.py's `numerics/padding` row checks it on a GPU). The models produce such rows only for padding
queries, whose outputs nothing reads.
"""

from __future__ import annotations

from typing import Literal

import jax
import jax.extend
import jax.numpy as jnp
from jaxtyping import Array, Bool, Float

AttentionImpl = Literal["xla", "cudnn"]
IMPLEMENTATIONS: tuple[str, ...] = ("xla", "cudnn")


def _is_cuda() -> bool:
    """The test JAX's cuDNN attention makes of the backend (a CUDA build, not ROCm)."""
    try:
        return jax.default_backend() == "gpu" and "cuda" in jax.extend.backend.get_backend().platform_version
    except Exception:  # noqa: BLE001 - no backend to ask: certainly no cuDNN
        return False


def _compute_capability() -> tuple[int, int]:
    major, minor = jax.devices()[0].compute_capability.split(".")
    return int(major), int(minor)


def cudnn_fallback(
    q_shape: tuple[int, ...], kv_len: int, dtype, has_mask: bool, *, on_cuda: bool | None = None, hopper: bool = True
) -> str:
    """Why cuDNN's fused kernel cannot take this call ("" when it can): the rule `attend` follows."""
    on_cuda = _is_cuda() if on_cuda is None else on_cuda
    if not on_cuda:
        return "not a CUDA backend"
    if jnp.dtype(dtype) not in (jnp.dtype(jnp.bfloat16), jnp.dtype(jnp.float16)):
        return f"dtype {jnp.dtype(dtype).name} (cuDNN takes bf16/fp16)"
    head_dim, max_dim = q_shape[-1], 256 if hopper else 128
    if head_dim % 8 or head_dim > max_dim:
        return f"head_dim {head_dim} (cuDNN: a multiple of 8, <= {max_dim})"
    return ""


def on_even_lengths(kernel):
    """`kernel(q, k, v, mask, causal)` called with the query and key lengths padded to even ones (cuDNN's backward
    takes no odd length), its output sliced back to the real queries: the same attention for every real query."""

    def call(q, k, v, mask, causal):
        t, s = q.shape[1], k.shape[1]
        pt, ps = t % 2, (t % 2 if causal else s % 2)
        if not (pt or ps):
            return kernel(q, k, v, mask, causal)
        rows = ((0, 0), (0, pt), (0, 0), (0, 0))
        keys = ((0, 0), (0, ps), (0, 0), (0, 0))
        q, k, v = jnp.pad(q, rows), jnp.pad(k, keys), jnp.pad(v, keys)
        if not causal and ps and mask is None:
            mask = jnp.ones((q.shape[0], 1, t, s), bool)
        if mask is not None:  # the padded key hidden from every query; the padded query row is never read
            mask = jnp.pad(mask, ((0, 0), (0, 0), (0, pt), (0, ps)), constant_values=False)
        return kernel(q, k, v, mask, causal)[:, :t]

    return call


def _cudnn_kernel(q, k, v, mask, causal):
    return jax.nn.dot_product_attention(q, k, v, mask=mask, is_causal=causal, implementation="cudnn")


def attend(
    q: Float[Array, "B T N H"],
    k: Float[Array, "B S K H"],
    v: Float[Array, "B S K H"],
    mask: Bool[Array, "B _ T S"] | None = None,
    causal: bool = False,
    implementation: AttentionImpl = "xla",
) -> Float[Array, "B T N H"]:
    """softmax(q k^T / sqrt(H), masked) v, by the named kernel (cuDNN falling back to XLA by `cudnn_fallback`)."""
    if implementation == "cudnn":
        on_cuda = _is_cuda()
        hopper = on_cuda and _compute_capability() >= (9, 0)
        if not cudnn_fallback(q.shape, k.shape[1], q.dtype, mask is not None, on_cuda=on_cuda, hopper=hopper):
            return on_even_lengths(_cudnn_kernel)(q, k, v, mask, causal)
    elif implementation != "xla":
        raise ValueError(f"attention: implementation must be one of {IMPLEMENTATIONS}, got {implementation!r}")
    return jax.nn.dot_product_attention(q, k, v, mask=mask, is_causal=causal)


def reference_attention(
    q: Float[Array, "B T N H"],
    k: Float[Array, "B S K H"],
    v: Float[Array, "B S K H"],
    mask: Bool[Array, "B _ T S"] | None = None,
    causal: bool = False,
) -> Float[Array, "B T N H"]:
    """The formula written out in float32 (keys repeated per group, masked logits at -inf-like, a fully masked row
    the mean of the values): what the tests hold both kernels to."""
    b, t, n, h = q.shape
    s, kh = k.shape[1], k.shape[2]
    k32 = jnp.repeat(k.astype(jnp.float32), n // kh, axis=2)
    v32 = jnp.repeat(v.astype(jnp.float32), n // kh, axis=2)
    logits = jnp.einsum("btnh,bsnh->bnts", q.astype(jnp.float32), k32) / jnp.sqrt(jnp.float32(h))
    keep = jnp.ones((b, n, t, s), bool)
    if mask is not None:
        keep = keep & mask
    if causal:
        keep = keep & jnp.tril(jnp.ones((t, s), bool))
    logits = jnp.where(keep, logits, jnp.float32(-1e30))
    return jnp.einsum("bnts,bsnh->btnh", jax.nn.softmax(logits, axis=-1), v32)
