"""The policy network: the pretrained video model plus an action head, flow matching (FM) or autoregressive bins (AR).

Training sequence: [prefix: text, frame t-1, frame t] [frame t+H: +SP3 only] [actions]. The prefix is causal, as
in pretraining, so its KV cache is the pretrained model's. The context the actions attend to is the prefix, and with
+SP3 also the future frame: as the official `generate_latent_state_action_pred`, +SP3 inference first generates the
future frame's tokens greedily over the prefix cache, then the actions attend to prefix + generated frame (so the
actions are coupled to the predicted frame, and inference pays for generating it). Action positions follow the
context in training and inference alike.

- FM (ViPRA's `ActionEncoder` / `action_head`, docs/sources.md §2): H action tokens, each
  `MLP([Linear(a_i), sinusoid(t)])`, GELU, dropout; a linear velocity head. The action block is causal (ViPRA) or
  bidirectional (pi0) by `action_attention`.
- AR: H x A tokens, one per action dimension, from per-dimension quantile bins; embedding = bin + dimension
  embeddings; a linear head over the bins; causal.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Literal

import jax
import jax.numpy as jnp
from flax import nnx
from jaxtyping import Array, Bool, Float, Int

from vipra_jax.models.transformer import KVCache, extend_cache
from vipra_jax.models.video_model import VideoModel, VideoModelShape


@dataclass(frozen=True)
class ActionShape:
    kind: Literal["fm", "ar"] = "fm"
    horizon: int = 14  # actions per chunk (`finetune.action_chunk`; 1 is the -AC ablation)
    action_dim: int = 7
    bins: int = 256  # AR only
    action_attention: Literal["causal", "bidirectional"] = "causal"  # FM only; AR decodes left to right
    future_frame_loss: bool = (
        False  # +SP3: the future frame before the actions (CE in training, generated at inference)
    )
    dropout: float = 0.1

    @property
    def action_tokens(self) -> int:
        return self.horizon * (self.action_dim if self.kind == "ar" else 1)


def time_embedding(t: Float[Array, " B"], dim: int, max_period: float = 1e4) -> Float[Array, "B D"]:
    """Sinusoidal embedding of t in [0, 1] used raw (ViPRA's convention)."""
    half = dim // 2
    freqs = jnp.exp(-math.log(max_period) * jnp.arange(half, dtype=jnp.float32) / half)
    args = t[:, None].astype(jnp.float32) * freqs[None]
    return jnp.concatenate([jnp.cos(args), jnp.sin(args)], axis=-1)


class PolicyModel(nnx.Module):
    def __init__(self, video_shape: VideoModelShape, action: ActionShape, *, rngs: nnx.Rngs):
        self.video = VideoModel(video_shape, rngs=rngs)
        self.action = action
        d = video_shape.transformer.width
        if action.kind == "fm":
            self.action_in = nnx.Linear(action.action_dim, d // 2, rngs=rngs)
            self.action_mlp1 = nnx.Linear(d // 2 + d // 2, d, rngs=rngs)
            self.action_mlp2 = nnx.Linear(d, d, rngs=rngs)
            self.action_out = nnx.Linear(d, action.action_dim, rngs=rngs)
        else:
            self.bin_embed = nnx.Embed(action.bins, d, embedding_init=nnx.initializers.normal(0.02), rngs=rngs)
            self.dim_embed = nnx.Param(jax.random.normal(rngs.params(), (action.action_dim, d)) * 0.02)
            self.bin_head = nnx.Linear(d, action.bins, use_bias=False, rngs=rngs)

    # ------------------------------------------------------------ embeddings

    def embed_noisy_actions(
        self, x: Float[Array, "B H A"], t: Float[Array, " B"], key: Array | None = None
    ) -> Float[Array, "B H D"]:
        d = self.video.shape.transformer.width
        a = self.action_in(x)
        te = jnp.broadcast_to(time_embedding(t, d // 2)[:, None], a.shape)
        h = jax.nn.gelu(self.action_mlp1(jnp.concatenate([a, te], axis=-1)))
        if key is not None and self.action.dropout > 0:  # training
            keep = jax.random.bernoulli(key, 1 - self.action.dropout, h.shape)
            h = jnp.where(keep, h / (1 - self.action.dropout), 0.0)
        return self.action_mlp2(h)

    def embed_action_tokens(self, tokens: Int[Array, "B K"], start: int = 0) -> Float[Array, "B K D"]:
        dims = (start + jnp.arange(tokens.shape[1])) % self.action.action_dim
        return self.bin_embed(tokens) + self.dim_embed[...][dims]

    # ------------------------------------------------------------ masks and positions

    def _suffix_mask(self, b: int, context_len: int) -> Bool[Array, "B K S"]:
        """Action queries against [context | actions] keys: the whole context, and their own block."""
        k = self.action.action_tokens
        own = jnp.ones((k, k), bool)
        if self.action.kind == "ar" or self.action.action_attention == "causal":
            own = jnp.tril(own)
        full = jnp.concatenate([jnp.ones((k, context_len), bool), own], axis=1)
        return jnp.broadcast_to(full, (b, k, context_len + k))

    def training_mask(self, b: int, prefix_len: int, future_len: int) -> Bool[Array, "B T T"]:
        """[prefix | future | actions]: prefix and future causal; actions see prefix and future, and their block."""
        k = self.action.action_tokens
        context = prefix_len + future_len
        t = context + k
        causal = jnp.tril(jnp.ones((t, t), bool))
        mask = causal.at[context:].set(self._suffix_mask(1, context)[0])
        return jnp.broadcast_to(mask, (b, t, t))

    # ------------------------------------------------------------ passes

    def prefix(self, batch: dict) -> tuple[KVCache, Float[Array, "B D"]]:
        """Run text + frames t-1, t once: (their KV cache, the last prefix hidden state)."""
        x = self.video.embed_prefix(batch)
        b, t, _ = x.shape
        h, cache = self.video.transformer(x, jnp.broadcast_to(jnp.arange(t), (b, t)))
        return cache, h[:, -1]

    def append_future(self, cache: KVCache, future: Int[Array, "B N"]) -> tuple[KVCache, Float[Array, "B D"]]:
        """+SP3: the context cache of prefix + the future frame `future` (N codes and <eov>), teacher-forced in one
        pass over the prefix cache: (prefix + future cache, the <eov> hidden state, which predicts action 0)."""
        x = self.video.embed_frame(future, self.video.shape.eov)
        b, n, _ = x.shape
        p = cache.k.shape[2]
        mask = jnp.concatenate([jnp.ones((n, p), bool), jnp.tril(jnp.ones((n, n), bool))], axis=1)
        h, own = self.video.transformer(
            x, jnp.broadcast_to(p + jnp.arange(n), (b, n)), jnp.broadcast_to(mask, (b, n, p + n)), prefix=cache
        )
        return extend_cache(cache, own), h[:, -1]

    def suffix(self, cache: KVCache, x: Float[Array, "B K D"]) -> Float[Array, "B K D"]:
        """The whole action block against the context cache; the cache is not changed (openpi's functional form)."""
        b, k, _ = x.shape
        p = cache.k.shape[2]
        h, _ = self.video.transformer(
            x, jnp.broadcast_to(p + jnp.arange(k), (b, k)), self._suffix_mask(b, p), prefix=cache
        )
        return h

    def velocity(self, cache: KVCache, x: Float[Array, "B H A"], t: Float[Array, " B"]) -> Float[Array, "B H A"]:
        """FM: the velocity field at (x, t) given the prefix cache (one suffix pass)."""
        return self.action_out(self.suffix(cache, self.embed_noisy_actions(x, t))).astype(jnp.float32)

    def full_forward(
        self, batch: dict, suffix: Float[Array, "B K D"], with_future: bool = False
    ) -> tuple[Float[Array, "B K D"], dict]:
        """One pass over [prefix | future (+SP3) | suffix embeddings], no cache: (suffix hidden states,
        {"last_context": [B, 1, D] (predicts the first AR token), "future": logits when `with_future`})."""
        v = self.video
        prefix = v.embed_prefix(batch)
        b, p, _ = prefix.shape
        parts, pos = [prefix], [jnp.arange(p)]
        n = 0
        if with_future:
            fut = v.embed_frame(batch["future"], v.shape.eov)
            n = fut.shape[1]
            parts.append(fut)
            pos.append(p + jnp.arange(n))
        k = suffix.shape[1]
        parts.append(suffix)
        pos.append(p + n + jnp.arange(k))
        x = jnp.concatenate(parts, axis=1)
        positions = jnp.broadcast_to(jnp.concatenate(pos), (b, x.shape[1]))
        h, _ = v.transformer(x, positions, self.training_mask(b, p, n))
        aux = {"last_context": h[:, p + n - 1 : p + n]}
        if n:
            tokens = v.shape.image_tokens  # position p - 1 + j predicts future token j
            aux["future"] = v.image_head(h[:, p - 1 : p - 1 + tokens]).astype(jnp.float32)
        return h[:, p + n :], aux
