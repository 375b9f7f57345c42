"""The decoding loops the policy heads share: the Euler integrator and greedy decoding over a KV cache.

The context is the prefix (text + frames t-1, t), run once; with +SP3 it is followed by the future frame, generated
greedily token by token over the prefix cache before any action (the official `generate_latent_state_action_pred`).
The context cache is an argument of every suffix pass and is never written (FM), or is copied once into a
fixed-size buffer that each decoding step fills at its own slot (AR actions, future-frame tokens), so every loop is a
single compiled `lax` loop with static shapes. t = 0 is noise and t = 1 the action chunk (ViPRA's convention).
The heads (models/fm_head.py, models/ar_head.py) call these with their own fields, logits and embeddings.
"""

from __future__ import annotations

from collections.abc import Callable

import jax
import jax.numpy as jnp
from jaxtyping import Array, Float, Int

from vipra_jax.models.transformer import KVCache, Transformer, extend_cache
from vipra_jax.models.video_model import VideoModel


def euler_integrate(
    field: Callable[[Array, Array], Array], x0: Float[Array, "B ..."], steps: int, unroll: bool = False
) -> Array:
    """x_{k+1} = x_k + dt * field(x_k, t_k), t_k = k dt, dt = 1 / steps, inside one `fori_loop` (fully unrolled
    with `unroll`)."""
    dt = 1.0 / steps
    b = x0.shape[0]

    def body(i, x):
        return x + dt * field(x, jnp.full((b,), i * dt, jnp.float32))

    return jax.lax.fori_loop(0, steps, body, x0, unroll=steps if unroll else 1)


def greedy_decode(
    transformer: Transformer,
    cache: KVCache,
    h_last: Float[Array, "B D"],
    n: int,
    logits: Callable[[Array], Array],
    embed: Callable[[Array, int], Array],
) -> tuple[Int[Array, "B n"], KVCache, Float[Array, "B D"]]:
    """`n` tokens after `cache`, token j the argmax of `logits(h)` of the hidden state before it, each step one
    token against a fixed-size buffer [cache | n slots]: (tokens, buffer with all n tokens, last hidden state)."""
    n_layers, b, p, kv, dh = cache.k.shape
    pad = jnp.zeros((n_layers, b, n, kv, dh), cache.k.dtype)
    buf = KVCache(jnp.concatenate([cache.k, pad], 2), jnp.concatenate([cache.v, pad.astype(cache.v.dtype)], 2))
    slots = jnp.arange(p + n)

    def step(carry, j):
        buf, h_last, tokens = carry
        tok = jnp.argmax(logits(h_last).astype(jnp.float32), axis=-1).astype(jnp.int32)
        tokens = tokens.at[:, j].set(tok)
        valid = jnp.concatenate([slots < p + j, jnp.array([True])])  # filled slots + the token itself
        mask = jnp.broadcast_to(valid, (b, 1, p + n + 1))
        h, own = transformer(embed(tok[:, None], j), jnp.full((b, 1), p + j), mask, prefix=buf)
        at = (0, 0, p + j, 0, 0)
        buf = KVCache(
            jax.lax.dynamic_update_slice(buf.k, own.k.astype(buf.k.dtype), at),
            jax.lax.dynamic_update_slice(buf.v, own.v.astype(buf.v.dtype), at),
        )
        return (buf, h[:, 0], tokens), None

    init = (buf, h_last, jnp.zeros((b, n), jnp.int32))
    (buf, h_last, tokens), _ = jax.lax.scan(step, init, jnp.arange(n))
    return tokens, buf, h_last


def generate_future(
    video: VideoModel, cache: KVCache, h_last: Float[Array, "B D"]
) -> tuple[Int[Array, "B N"], KVCache, Float[Array, "B D"]]:
    """+SP3: the future frame's N image codes, greedily over the prefix cache (its special tokens are never
    chosen), then <eov> forced: (codes, prefix + future cache, the <eov> hidden state)."""
    s = video.shape
    tokens, buf, h = greedy_decode(
        video.transformer,
        cache,
        h_last,
        s.image_tokens,
        lambda h: video.image_head(h)[..., : s.image_codes],
        lambda tok, j: video.image_embed(tok),
    )
    b, p = tokens.shape[0], buf.k.shape[2]
    eov = video.image_embed(jnp.full((b, 1), s.eov, jnp.int32))
    h, own = video.transformer(eov, jnp.full((b, 1), p), jnp.ones((b, 1, p + 1), bool), prefix=buf)
    return tokens, extend_cache(buf, own), h[:, 0]
