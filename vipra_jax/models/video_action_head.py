"""The token policies' network: the pretrained video model plus an action head, behind one interface.

`VideoActionHead` is the base: `compute_loss(rng, obs, actions)` for finetuning and `sample_actions(rng, obs)` for
inference, both over typed batches (`models.batch`). Its heads are siblings: `FlowMatchingHead` (ViPRA-FM,
models/fm_head.py) and `BinnedHead` (ViPRA-AR, models/ar_head.py); `loaders.policy` picks one from the config.

Training sequence: [prefix: text, frame t-1, frame t, (pixel tokens)] [frame t+H: +SP3 only] [actions]. The prefix
is causal, as in pretraining, so its KV cache is the pretrained model's; with `pixel_encoder resnet` a few tokens of
frames t-1, t's pixels (models/pixel_encoder.py) follow frame t's tokens inside it (docs/differences.md): fresh
weights, or those of a video model pretrained with pixel tokens at the same positions (`pretrain.model.pixel_encoder`).
The context the actions attend to is the prefix, and with +SP3 also the future frame: as the official
`generate_latent_state_action_pred`, +SP3 inference first generates the future frame's tokens greedily over the
prefix cache, then the actions attend to prefix + generated frame (so the actions are coupled to the predicted
frame, and inference pays for generating it). Action positions follow the context in training and inference alike.
Everything about the context (passes, masks, positions, caches) lives in the base; a head says how many tokens a
chunk takes, whether its block is causal, how it embeds and reads them.
"""

from __future__ import annotations

import abc
import dataclasses
import json
from dataclasses import dataclass

import jax.numpy as jnp
import numpy as np
from flax import nnx
from jaxtyping import Array, Bool, Float, Int

from vipra_jax.architecture import ActionModelConfig
from vipra_jax.fields import AtLeast1, check_fields
from vipra_jax.models import sampling
from vipra_jax.models.action_norm import ActionBins
from vipra_jax.models.batch import Actions, Observation, spec
from vipra_jax.models.losses import cross_entropy
from vipra_jax.models.pixel_encoder import PixelEncoderShape, PixelTokens
from vipra_jax.models.transformer import KVCache, extend_cache
from vipra_jax.models.video_model import VideoModel, VideoModelShape

# `action.json` predates the config part's names: its head is `kind`, its chunk `horizon` (every artifact keeps them)
_FILE_NAMES = {"head": "kind", "action_chunk": "horizon"}


@dataclass(frozen=True)
class ActionShape(ActionModelConfig):
    """The `finetune.model` part (`vipra_jax.architecture`, where each field is declared) plus the action size."""

    action_dim: AtLeast1 = 7  # data.action_dim

    def __post_init__(self) -> None:
        object.__setattr__(self, "pixel_widths", tuple(self.pixel_widths))  # JSON gives a list; a shape is hashable
        check_fields(self, "finetune.model")

    @property
    def kind(self) -> str:
        """The head (`head`), as `action.json` and the heads' registry name it."""
        return self.head

    @property
    def horizon(self) -> int:
        """Actions per chunk (`action_chunk`), as `action.json` and the closed loop name it."""
        return self.action_chunk

    @property
    def pixels(self) -> PixelEncoderShape | None:
        """The pixel encoder's layout, None without one."""
        return PixelEncoderShape.of(self)

    def to_json(self) -> bytes:
        """`action.json`: without the pixel fields when there is no pixel encoder (the file it was before them)."""
        d = {_FILE_NAMES.get(k, k): v for k, v in dataclasses.asdict(self).items()}
        if self.pixel_encoder == "none":
            d = {k: v for k, v in d.items() if not k.startswith("pixel_")}
        if self.image_tokens == "read":
            d.pop("image_tokens")
        return json.dumps(d, indent=1, sort_keys=True).encode()

    @classmethod
    def from_json(cls, text: str) -> ActionShape:
        """The shape of an `action.json` (`to_json`'s, old or new: the file's names are the same)."""
        inverse = {v: k for k, v in _FILE_NAMES.items()}
        return cls(**{inverse.get(k, k): v for k, v in json.loads(text).items()})


class VideoActionHead(nnx.Module, abc.ABC):
    """The video model and an action head. A head's parameters are created after the video model's, from the same
    `rngs`. `future_frame_weight` weighs +SP3's future-frame CE in the loss."""

    def __init__(
        self, video_shape: VideoModelShape, action: ActionShape, *, future_frame_weight: float = 1.0, rngs: nnx.Rngs
    ):
        # the pixel tokens are the policy's own (`finetune.model.pixel_*`), whatever the pretrained model had: a
        # pretrained encoder of the same layout is loaded into them (`loaders.policy.load_pretrained_weights`)
        self.video = VideoModel(video_shape.without_pixels(), rngs=rngs)
        self.action = action
        self.future_frame_weight = future_frame_weight
        if action.pixels is not None:  # fresh weights, or the pretrained encoder's once loaded
            self.pixel_tokens = PixelTokens(
                action.pixels, action.pixel_tokens, video_shape.transformer.width, rngs=rngs
            )

    @property
    def reads_pixels(self) -> bool:
        """Whether the prefix reads `Observation.images` (frames t-1, t) beside the image tokens."""
        return self.action.pixels is not None

    # ------------------------------------------------------------ what a head defines

    @classmethod
    @abc.abstractmethod
    def create(
        cls,
        video_shape: VideoModelShape,
        action: ActionShape,
        *,
        rngs: nnx.Rngs,
        flow=None,
        bins: ActionBins | None = None,
        future_frame_weight: float = 1.0,
    ) -> VideoActionHead:
        """The head from the settings every head is offered (FM's `flow`, AR's `bins`); each takes its own."""

    @classmethod
    def fit_bins(cls, action: ActionShape, actions: Float[np.ndarray, "N A"]) -> ActionBins | None:
        """Bins the head tokenises normalised training actions into, fitted on them (none by default)."""
        del action, actions
        return None

    @property
    @abc.abstractmethod
    def action_tokens(self) -> int:
        """Tokens of one action chunk in the sequence."""

    @property
    @abc.abstractmethod
    def causal_actions(self) -> bool:
        """Whether an action token sees only the action tokens before it (else the whole block)."""

    @abc.abstractmethod
    def compute_loss(self, rng: Array, obs: Observation, actions: Actions) -> tuple[Float[Array, ""], dict]:
        """(loss, metrics) of a batch: the head's action loss, + SP3's future-frame CE; `rng` draws its noise."""

    @abc.abstractmethod
    def sample_actions(self, rng: Array, obs: Observation) -> Float[Array, "B H A"]:
        """Normalised action chunks for observations of image tokens. `rng`: one key, or one per example ([B] keys,
        so that an example's sample does not depend on the batch it is in)."""

    @abc.abstractmethod
    def actions_spec(self, batch_size: int) -> Actions:
        """Shapes and dtypes of the `Actions` that `compute_loss` reads."""

    def head_files(self) -> dict[str, bytes]:
        """Files an artifact needs besides the weights to rebuild this head (none by default)."""
        return {}

    def inputs_spec(self, batch_size: int, image_size: int | None = None) -> tuple[Observation, Actions]:
        """Shapes and dtypes of a finetuning batch: (observation of image tokens, and with a pixel encoder the
        frames' pixels, `image_size` square, actions)."""
        obs = self.video.shape.observation_spec(batch_size, future=self.action.future_frame_loss)
        if self.reads_pixels:
            if image_size is None:
                raise ValueError("policy: inputs_spec of a policy with a pixel encoder needs the frames' image_size")
            obs = obs.replace(images=spec((batch_size, 2, image_size, image_size, 3), "uint8"))
        return obs, self.actions_spec(batch_size)

    # ------------------------------------------------------------ masks and positions

    def _suffix_mask(self, b: int, context_len: int) -> Bool[Array, "B K S"]:
        """Action queries against [context | actions] keys: the whole context, and their own block."""
        k = self.action_tokens
        own = jnp.ones((k, k), bool)
        if self.causal_actions:
            own = jnp.tril(own)
        full = jnp.concatenate([jnp.ones((k, context_len), bool), own], axis=1)
        return jnp.broadcast_to(full, (b, k, context_len + k))

    def training_mask(self, b: int, prefix_len: int, future_len: int) -> Bool[Array, "B T T"]:
        """[prefix | future | actions]: prefix and future causal; actions see prefix and future, and their block."""
        k = self.action_tokens
        context = prefix_len + future_len
        t = context + k
        causal = jnp.tril(jnp.ones((t, t), bool))
        mask = causal.at[context:].set(self._suffix_mask(1, context)[0])
        return jnp.broadcast_to(mask, (b, t, t))

    # ------------------------------------------------------------ passes

    def embed_prefix(self, obs: Observation) -> Float[Array, "B Tp D"]:
        """[text][frame t-1][frame t] as pretrained, then (with a pixel encoder) its tokens of `obs.images`: after
        the image tokens, so the prefix's causal mask and KV cache cover them like any prefix position. With
        `image_tokens` "blank" every image-token position holds token 0 (the layout stays, the frames' tokens go)."""
        if self.action.image_tokens == "blank":
            obs = obs.replace(frames=jnp.zeros_like(obs.frames))
        x = self.video.embed_prefix(obs)
        if not self.reads_pixels:
            return x
        if obs.images is None:
            raise ValueError("policy: finetune.model.pixel_encoder resnet reads obs.images (frames t-1, t); got none")
        return jnp.concatenate([x, self.pixel_tokens(obs.images).astype(x.dtype)], axis=1)

    def prefix(self, obs: Observation) -> tuple[KVCache, Float[Array, "B D"]]:
        """Run text + frames t-1, t (+ pixel tokens) once: (their KV cache, the last prefix hidden state)."""
        x = self.embed_prefix(obs)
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

    def context(self, obs: Observation) -> tuple[KVCache, Float[Array, "B D"], Int[Array, "B N"] | None]:
        """What the actions attend to at inference: (its cache, the hidden state predicting the first action token,
        the future-frame codes generated with +SP3, else None)."""
        cache, h_last = self.prefix(obs)
        if not self.action.future_frame_loss:
            return cache, h_last, None
        future, cache, h_last = sampling.generate_future(self.video, cache, h_last)
        return cache, h_last, future

    def suffix(self, cache: KVCache, x: Float[Array, "B K D"]) -> Float[Array, "B K D"]:
        """The whole action block against the context cache; the cache is not changed (openpi's functional form)."""
        b, k, _ = x.shape
        p = cache.k.shape[2]
        h, _ = self.video.transformer(
            x, jnp.broadcast_to(p + jnp.arange(k), (b, k)), self._suffix_mask(b, p), prefix=cache
        )
        return h

    def full_forward(
        self, obs: Observation, suffix: Float[Array, "B K D"], with_future: bool = False
    ) -> tuple[Float[Array, "B K D"], dict]:
        """One pass over [prefix | future (+SP3: `obs.future`) | suffix embeddings], no cache: (suffix hidden
        states, {"last_context": [B, 1, D] (predicts the first AR token), "future": logits when `with_future`})."""
        v = self.video
        prefix = self.embed_prefix(obs)
        b, p, _ = prefix.shape
        parts, pos = [prefix], [jnp.arange(p)]
        n = 0
        if with_future:
            fut = v.embed_frame(obs.future, v.shape.eov)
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

    def add_future_loss(
        self, obs: Observation, aux: dict, loss: Float[Array, ""], metrics: dict
    ) -> tuple[Float[Array, ""], dict]:
        """The head's action loss + (with +SP3) `future_frame_weight` x the future frame's token CE."""
        if self.action.future_frame_loss:
            ce, metrics["acc/future"] = cross_entropy(aux["future"], obs.future)
            metrics["ce/future"] = ce
            loss = loss + self.future_frame_weight * ce
        metrics["loss"] = loss
        return loss, metrics
