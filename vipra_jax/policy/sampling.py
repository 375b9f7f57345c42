"""Action sampling over a context KV cache: the flow-matching Euler integrator and greedy autoregressive decoding.

The context is the prefix (text + frames t-1, t), run once; with +SP3 it is followed by the future frame, generated
greedily token by token over the prefix cache before any action (the official `generate_latent_state_action_pred`).
The context cache is an argument of every suffix pass and is never written (FM), or is copied once into a
fixed-size buffer that each decoding step fills at its own slot (AR actions, future-frame tokens), so every loop is a
single compiled `lax` loop with static shapes. t = 0 is noise and t = 1 the action chunk (ViPRA's convention).
"""

from __future__ import annotations

from collections.abc import Callable

import jax
import jax.numpy as jnp
from jaxtyping import Array, Float, Int

from vipra_jax.models.policy_model import PolicyModel
from vipra_jax.models.transformer import KVCache, extend_cache


def euler_integrate(field: Callable[[Array, Array], Array], x0: Float[Array, "B ..."], steps: int) -> Array:
    """x_{k+1} = x_k + dt * field(x_k, t_k), t_k = k dt, dt = 1 / steps, inside one `fori_loop`."""
    dt = 1.0 / steps
    b = x0.shape[0]

    def body(i, x):
        return x + dt * field(x, jnp.full((b,), i * dt, jnp.float32))

    return jax.lax.fori_loop(0, steps, body, x0)


def euler(model: PolicyModel, cache: KVCache, noise: Float[Array, "B H A"], steps: int) -> Float[Array, "B H A"]:
    """From x_0 = noise to the action chunk at t = 1; one suffix pass against the context cache per step."""
    return euler_integrate(lambda x, t: model.velocity(cache, x, t), noise, steps)


def euler_uncached(model: PolicyModel, batch: dict, noise: Float[Array, "B H A"], steps: int) -> Float[Array, "B H A"]:
    """The same integrator recomputing the context at every step (the reference the cache must match); +SP3 reads
    the future frame from `batch["future"]`."""
    sp3 = model.action.future_frame_loss

    def field(x, t):
        h, _ = model.full_forward(batch, model.embed_noisy_actions(x, t), with_future=sp3)
        return model.action_out(h).astype(jnp.float32)

    return euler_integrate(field, noise, steps)


def greedy_decode(
    model: PolicyModel,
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
        h, own = model.video.transformer(embed(tok[:, None], j), jnp.full((b, 1), p + j), mask, prefix=buf)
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
    model: PolicyModel, cache: KVCache, h_last: Float[Array, "B D"]
) -> tuple[Int[Array, "B N"], KVCache, Float[Array, "B D"]]:
    """+SP3: the future frame's N image codes, greedily over the prefix cache (its special tokens are never
    chosen), then <eov> forced: (codes, prefix + future cache, the <eov> hidden state)."""
    v = model.video
    s = v.shape
    tokens, buf, h = greedy_decode(
        model,
        cache,
        h_last,
        s.image_tokens,
        lambda h: v.image_head(h)[..., : s.image_codes],
        lambda tok, j: v.image_embed(tok),
    )
    b, p = tokens.shape[0], buf.k.shape[2]
    eov = v.image_embed(jnp.full((b, 1), s.eov, jnp.int32))
    h, own = v.transformer(eov, jnp.full((b, 1), p), jnp.ones((b, 1, p + 1), bool), prefix=buf)
    return tokens, extend_cache(buf, own), h[:, 0]


def context(model: PolicyModel, batch: dict) -> tuple[KVCache, Float[Array, "B D"], Int[Array, "B N"] | None]:
    """What the actions attend to: (its cache, the hidden state predicting the first action token, the generated
    future-frame codes with +SP3, else None)."""
    cache, h_last = model.prefix(batch)
    if not model.action.future_frame_loss:
        return cache, h_last, None
    future, cache, h_last = generate_future(model, cache, h_last)
    return cache, h_last, future


def sample_fm(model: PolicyModel, batch: dict, noise: Float[Array, "B H A"], steps: int) -> Float[Array, "B H A"]:
    cache, _, _ = context(model, batch)
    return euler(model, cache, noise, steps)


def decode_ar(model: PolicyModel, batch: dict) -> Int[Array, "B K"]:
    """Greedy decoding of the H x A action tokens, each step one token against the growing cache."""
    cache, h_last, _ = context(model, batch)
    tokens, _, _ = greedy_decode(
        model,
        cache,
        h_last,
        model.action.action_tokens,
        model.bin_head,
        lambda tok, j: model.embed_action_tokens(tok, j),
    )
    return tokens
