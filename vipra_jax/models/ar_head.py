"""ViPRA-AR: the autoregressive head over per-dimension action bins.

H x A tokens, one per action dimension, from per-dimension quantile bins (`models.action_norm.ActionBins`, fitted on
the training demos); embedding = bin + dimension embeddings; a linear head over the bins; causal. Training is the
bins' cross-entropy, token j predicted from the position before it (the first from the context's last position);
sampling decodes greedily, one token per step against the context's KV cache, and decodes each bin to its value.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
from flax import nnx
from jaxtyping import Array, Float, Int

from vipra_jax.models import sampling
from vipra_jax.models.action_norm import ActionBins
from vipra_jax.models.batch import Actions, Observation, spec
from vipra_jax.models.losses import cross_entropy
from vipra_jax.models.video_action_head import ActionShape, VideoActionHead
from vipra_jax.models.video_model import VideoModelShape


class BinnedHead(VideoActionHead):
    """`bins` (static, not a parameter) decode sampled tokens to actions; a model built before they are fitted can
    train (its targets are the batch's tokens) but not sample."""

    def __init__(
        self,
        video_shape: VideoModelShape,
        action: ActionShape,
        *,
        bins: ActionBins | None = None,
        future_frame_weight: float = 1.0,
        rngs: nnx.Rngs,
    ):
        if bins is not None and (len(bins.values) != action.action_dim or bins.bins != action.bins):
            raise ValueError(
                f"action bins: {len(bins.values)} dimensions x {bins.bins} bins, the head has "
                f"{action.action_dim} x {action.bins} (finetune.model.bins)"
            )
        super().__init__(video_shape, action, future_frame_weight=future_frame_weight, rngs=rngs)
        self.bins = bins
        d = video_shape.transformer.width
        self.bin_embed = nnx.Embed(action.bins, d, embedding_init=nnx.initializers.normal(0.02), rngs=rngs)
        self.dim_embed = nnx.Param(jax.random.normal(rngs.params(), (action.action_dim, d)) * 0.02)
        self.bin_head = nnx.Linear(d, action.bins, use_bias=False, rngs=rngs)

    @classmethod
    def create(cls, video_shape, action, *, rngs, flow=None, bins=None, future_frame_weight=1.0):
        del flow  # greedy decoding, no integrator
        return cls(video_shape, action, bins=bins, future_frame_weight=future_frame_weight, rngs=rngs)

    @classmethod
    def fit_bins(cls, action: ActionShape, actions: Float[np.ndarray, "N A"]) -> ActionBins:
        return ActionBins.fit(actions, action.bins)

    @property
    def action_tokens(self) -> int:
        return self.action.horizon * self.action.action_dim

    @property
    def causal_actions(self) -> bool:
        return True

    def head_files(self) -> dict[str, bytes]:
        return {} if self.bins is None else {"bins.json": self.bins.to_json()}

    def actions_spec(self, batch_size: int) -> Actions:
        a = self.action
        return Actions(
            spec((batch_size, a.horizon, a.action_dim), "float32"), spec((batch_size, self.action_tokens), "int32")
        )

    def embed_action_tokens(self, tokens: Int[Array, "B K"], start: int = 0) -> Float[Array, "B K D"]:
        dims = (start + jnp.arange(tokens.shape[1])) % self.action.action_dim
        return self.bin_embed(tokens) + self.dim_embed[...][dims]

    def compute_loss(self, rng: Array, obs: Observation, actions: Actions) -> tuple[Float[Array, ""], dict]:
        del rng  # teacher-forced, no noise
        tokens = actions.tokens
        h, aux = self.full_forward(obs, self.embed_action_tokens(tokens), with_future=self.action.future_frame_loss)
        # position p - 1 + j predicts token j: shift by one, the first from the last context position
        logits = self.bin_head(jnp.concatenate([aux.pop("last_context"), h[:, :-1]], axis=1)).astype(jnp.float32)
        metrics = {}
        loss, metrics["acc/actions"] = cross_entropy(logits, tokens)
        metrics["ce/actions"] = loss
        return self.add_future_loss(obs, aux, loss, metrics)

    def decode(self, obs: Observation) -> Int[Array, "B K"]:
        """Greedy decoding of the H x A action tokens, each step one token against the growing cache."""
        cache, h_last, _ = self.context(obs)
        tokens, _, _ = sampling.greedy_decode(
            self.video.transformer,
            cache,
            h_last,
            self.action_tokens,
            self.bin_head,
            lambda tok, j: self.embed_action_tokens(tok, j),
        )
        return tokens

    def sample_actions(self, rng: Array, obs: Observation) -> Float[Array, "B H A"]:
        del rng  # greedy: the same observation gives the same chunk
        if self.bins is None:
            raise ValueError("policy: an AR model needs its action bins to sample (bins.json of its artifact)")
        a = self.action
        return self.bins.decode(self.decode(obs).reshape(obs.batch_size, a.horizon, a.action_dim))
