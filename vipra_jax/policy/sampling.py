"""Action sampling over a prefix KV cache: the flow-matching Euler integrator and greedy autoregressive decoding.

The prefix (text + frames t-1, t) runs once; its cache is an argument of every suffix pass and is never written
(FM), or is copied once into a fixed-size buffer that each decoding step fills at its own slot (AR), so both loops
are single compiled `lax` loops with static shapes. t = 0 is noise and t = 1 the action chunk (ViPRA's convention).
"""

from __future__ import annotations

from collections.abc import Callable

import jax
import jax.numpy as jnp
from jaxtyping import Array, Float, Int

from vipra_jax.models.policy_model import PolicyModel
from vipra_jax.models.transformer import KVCache


def euler_integrate(field: Callable[[Array, Array], Array], x0: Float[Array, "B ..."], steps: int) -> Array:
    """x_{k+1} = x_k + dt * field(x_k, t_k), t_k = k dt, dt = 1 / steps, inside one `fori_loop`."""
    dt = 1.0 / steps
    b = x0.shape[0]

    def body(i, x):
        return x + dt * field(x, jnp.full((b,), i * dt, jnp.float32))

    return jax.lax.fori_loop(0, steps, body, x0)


def euler(model: PolicyModel, cache: KVCache, noise: Float[Array, "B H A"], steps: int) -> Float[Array, "B H A"]:
    """From x_0 = noise to the action chunk at t = 1; one suffix pass against the prefix cache per step."""
    return euler_integrate(lambda x, t: model.velocity(cache, x, t), noise, steps)


def euler_uncached(model: PolicyModel, batch: dict, noise: Float[Array, "B H A"], steps: int) -> Float[Array, "B H A"]:
    """The same integrator recomputing the prefix at every step (the reference the cache must match)."""

    def field(x, t):
        h, _ = model.full_forward(batch, model.embed_noisy_actions(x, t))
        return model.action_out(h).astype(jnp.float32)

    return euler_integrate(field, noise, steps)


def sample_fm(model: PolicyModel, batch: dict, noise: Float[Array, "B H A"], steps: int) -> Float[Array, "B H A"]:
    cache, _ = model.prefix(batch)
    return euler(model, cache, noise, steps)


def decode_ar(model: PolicyModel, batch: dict) -> Int[Array, "B K"]:
    """Greedy decoding of the H x A action tokens, each step one token against the growing cache."""
    cache, h_last = model.prefix(batch)
    k = model.action.action_tokens
    n_layers, b, p, kv, dh = cache.k.shape
    pad = jnp.zeros((n_layers, b, k, kv, dh), cache.k.dtype)
    buf = KVCache(jnp.concatenate([cache.k, pad], 2), jnp.concatenate([cache.v, pad.astype(cache.v.dtype)], 2))
    slots = jnp.arange(p + k)

    def step(carry, j):
        buf, h_last, tokens = carry
        tok = jnp.argmax(model.bin_head(h_last).astype(jnp.float32), axis=-1).astype(jnp.int32)
        tokens = tokens.at[:, j].set(tok)
        x = model.embed_action_tokens(tok[:, None], start=j)
        valid = jnp.concatenate([slots < p + j, jnp.array([True])])  # filled slots + the token itself
        mask = jnp.broadcast_to(valid, (b, 1, p + k + 1))
        h, own = model.video.transformer(x, jnp.full((b, 1), p + j), mask, prefix=buf)
        at = (0, 0, p + j, 0, 0)
        buf = KVCache(
            jax.lax.dynamic_update_slice(buf.k, own.k.astype(buf.k.dtype), at),
            jax.lax.dynamic_update_slice(buf.v, own.v.astype(buf.v.dtype), at),
        )
        return (buf, h[:, 0], tokens), None

    init = (buf, h_last, jnp.zeros((b, k), jnp.int32))
    (_, _, tokens), _ = jax.lax.scan(step, init, jnp.arange(k))
    return tokens
