"""The multimodal video model: text, image-token and latent-action embeddings around the LLaMA-style decoder.

Pretraining sequence (the official layout, docs/sources.md §2), one causal stream:

    [text x L] [frame t-1: N codes, <eof>] [frame t: N codes, <eov>] ([pixel tokens x P])
    [frame t+H: N codes, <eov>] [latent chunk: K x (C codes, <sep>)]

The future frame (the "latent state") reuses the image vocabulary, embedding and head; the latent action vocabulary
is the LAM codebook plus the separator. Segment positions are static, so each head runs only on the positions that
predict its tokens (position p predicts token p + 1). Ablations drop segments: no future frame (-SP2), no latents
(-LA), K = 1 (-AC). Text is either BPE ids (own embedding and head, next-token loss) or frozen MiniLM features
projected to the width (inputs only). With `pixel_encoder resnet` (`pretrain.model.pixel_encoder`), P tokens of
frames t-1, t's pixels (`models.pixel_encoder.PixelTokens`) follow frame t's tokens: inputs only, no loss, at the
positions the policy's prefix gives them (models/video_action_head.py), so a policy's prefix is this model's.
Inputs are typed (`models.batch`): an `Observation` and the latent chunk.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Literal

import jax.numpy as jnp
from flax import nnx
from jaxtyping import Array, Float, Int

from vipra_jax.models.batch import Observation, Text, TokenBatch, spec
from vipra_jax.models.pixel_encoder import PixelEncoderShape, PixelTokens
from vipra_jax.models.text import MINILM_WIDTH
from vipra_jax.models.transformer import Transformer, TransformerShape

TextEncoder = Literal["minilm", "bpe"]


@dataclass(frozen=True)
class VideoModelShape:
    transformer: TransformerShape
    text_encoder: TextEncoder
    text_vocab: int  # BPE vocabulary (unused with MiniLM)
    text_len: int
    image_codes: int  # image tokenizer codebook size
    image_tokens: int  # tokens per frame
    latent_codes: int  # LAM codebook size
    codes_per_transition: int
    latent_chunk: int  # K transitions
    future_frame: bool = True
    latent_actions: bool = True
    # pixel tokens after frame t (`pretrain.model.pixel_*`); "none": the paper's token-only sequence
    pixel_encoder: Literal["none", "resnet"] = "none"
    pixel_tokens: int = 4
    pixel_widths: tuple[int, ...] = (8, 16)
    pixel_blocks: int = 1
    pixel_groups: int = 4
    pixel_stem_stride: int = 1
    pixel_keypoints: int = 16

    def __post_init__(self) -> None:
        object.__setattr__(self, "pixel_widths", tuple(self.pixel_widths))  # JSON gives a list; a shape is hashable

    @property
    def pixels(self) -> PixelEncoderShape | None:
        """The pixel encoder's layout, None without one."""
        return PixelEncoderShape.of(self)

    def without_pixels(self) -> VideoModelShape:
        """This shape with no pixel encoder (every `pixel_*` field at its default): a policy's video model, whose
        pixel tokens are the policy's own (`VideoActionHead.pixel_tokens`)."""
        defaults = {f.name: f.default for f in dataclasses.fields(self) if f.name.startswith("pixel_")}
        return dataclasses.replace(self, **defaults)

    @property
    def eof(self) -> int:
        return self.image_codes

    @property
    def eov(self) -> int:
        return self.image_codes + 1

    @property
    def image_vocab(self) -> int:
        return self.image_codes + 2

    @property
    def separator(self) -> int:
        return self.latent_codes

    @property
    def latent_vocab(self) -> int:
        return self.latent_codes + 1

    def spans(self) -> dict[str, tuple[int, int]]:
        """Segment name -> (start, length) in the pretraining sequence, in order."""
        lengths = {"text": self.text_len, "frame_prev": self.image_tokens + 1, "frame": self.image_tokens + 1}
        if self.pixels is not None:
            lengths["pixels"] = self.pixel_tokens
        if self.future_frame:
            lengths["future"] = self.image_tokens + 1
        if self.latent_actions:
            lengths["latents"] = self.latent_chunk * (self.codes_per_transition + 1)
        out, start = {}, 0
        for name, n in lengths.items():
            out[name] = (start, n)
            start += n
        return out

    @property
    def seq_len(self) -> int:
        start, n = list(self.spans().values())[-1]
        return start + n

    def observation_spec(self, batch_size: int, *, future: bool) -> Observation:
        """Shapes and dtypes of an observation of image tokens (`future`: with frame t+H's tokens)."""
        b, n, length = batch_size, self.image_tokens, self.text_len
        if self.text_encoder == "bpe":
            text = Text(spec((b, length), bool), ids=spec((b, length), "int32"))
        else:
            text = Text(spec((b, length), bool), features=spec((b, length, MINILM_WIDTH), "float32"))
        return Observation(text, spec((b, 2, n), "int32"), spec((b, n), "int32") if future else None)

    def inputs_spec(self, batch_size: int, image_size: int | None = None) -> TokenBatch:
        """Shapes and dtypes of a pretraining batch (what `pretrain_losses` reads); with a pixel encoder also frames
        t-1, t's pixels, `image_size` square."""
        obs = self.observation_spec(batch_size, future=self.future_frame)
        if self.pixels is not None:
            if image_size is None:
                raise ValueError("video model: inputs_spec of a model with a pixel encoder needs the image_size")
            obs = obs.replace(images=spec((batch_size, 2, image_size, image_size, 3), "uint8"))
        latents = spec((batch_size, self.latent_chunk, self.codes_per_transition), "int32")
        return TokenBatch(obs, latents if self.latent_actions else None)


def _embed(num: int, dim: int, rngs: nnx.Rngs) -> nnx.Embed:
    return nnx.Embed(num, dim, embedding_init=nnx.initializers.normal(0.02), rngs=rngs)


class VideoModel(nnx.Module):
    def __init__(self, shape: VideoModelShape, *, rngs: nnx.Rngs):
        self.shape = shape
        d, dt = shape.transformer.width, shape.transformer.compute_dtype

        def head(vocab):
            return nnx.Linear(d, vocab, use_bias=False, dtype=dt, rngs=rngs)

        if shape.text_encoder == "bpe":
            self.text_embed = _embed(shape.text_vocab, d, rngs)
            self.text_head = head(shape.text_vocab)
        else:
            self.text_proj = nnx.Linear(MINILM_WIDTH, d, rngs=rngs)
            self.text_pad = nnx.Param(jnp.zeros((d,), jnp.float32))
        self.image_embed = _embed(shape.image_vocab, d, rngs)
        self.image_head = head(shape.image_vocab)
        self.latent_embed = _embed(shape.latent_vocab, d, rngs)
        self.latent_head = head(shape.latent_vocab)
        self.transformer = Transformer(shape.transformer, rngs=rngs)
        if shape.pixels is not None:  # last: the other parameters draw what they drew without it
            self.pixel_tokens = PixelTokens(shape.pixels, shape.pixel_tokens, d, rngs=rngs)

    # ------------------------------------------------------------ embeddings

    def embed_text(self, text: Text) -> Float[Array, "B L D"]:
        if self.shape.text_encoder == "bpe":
            return self.text_embed(text.ids)
        valid = text.valid[..., None].astype(jnp.float32)
        return self.text_proj(text.features) * valid + self.text_pad[...] * (1 - valid)

    def embed_frame(self, tokens: Int[Array, "B N"], end: int) -> Float[Array, "B N1 D"]:
        end_col = jnp.full((tokens.shape[0], 1), end, tokens.dtype)
        return self.image_embed(jnp.concatenate([tokens, end_col], axis=1))

    def embed_latents(self, codes: Int[Array, "B K C"]) -> Float[Array, "B KC1 D"]:
        b, k, _ = codes.shape
        sep = jnp.full((b, k, 1), self.shape.separator, codes.dtype)
        return self.latent_embed(jnp.concatenate([codes, sep], axis=2).reshape(b, -1))

    def embed_prefix(self, obs: Observation) -> Float[Array, "B Tp D"]:
        """[text][frame t-1][frame t]([pixel tokens of `obs.images`]): the conditioning every stage shares (the
        policy's prefix)."""
        s = self.shape
        parts = [
            self.embed_text(obs.text),
            self.embed_frame(obs.frames[:, 0], s.eof),
            self.embed_frame(obs.frames[:, 1], s.eov),
        ]
        if s.pixels is not None:
            if obs.images is None:
                raise ValueError("video model: pretrain.model.pixel_encoder resnet reads obs.images (frames t-1, t)")
            parts.append(self.pixel_tokens(obs.images).astype(parts[0].dtype))
        return jnp.concatenate(parts, axis=1)

    def embed(self, batch: TokenBatch) -> Float[Array, "B T D"]:
        s = self.shape
        parts = [self.embed_prefix(batch.obs)]
        if s.future_frame:
            parts.append(self.embed_frame(batch.obs.future, s.eov))
        if s.latent_actions:
            parts.append(self.embed_latents(batch.latents[:, : s.latent_chunk]))
        return jnp.concatenate(parts, axis=1)

    # ------------------------------------------------------------ forward

    def __call__(self, batch: TokenBatch) -> dict[str, Float[Array, "..."]]:
        """Teacher-forced logits (float32) for every predicted segment:
        text [B, L-1, Vt] (BPE only), frame / future [B, N, Vi], latents [B, K, C, Vl]."""
        s = self.shape
        x = self.embed(batch)
        b, t, _ = x.shape
        h, _ = self.transformer(x, jnp.broadcast_to(jnp.arange(t), (b, t)))

        def predicting(name: str, n: int):  # hidden states whose next token is token 0..n-1 of the segment
            start = s.spans()[name][0]
            return h[:, start - 1 : start - 1 + n] if start else h[:, : n - 1]

        out = {}
        if s.text_encoder == "bpe":
            out["text"] = self.text_head(predicting("text", s.text_len)).astype(jnp.float32)
        n = s.image_tokens
        out["frame"] = self.image_head(predicting("frame", n)).astype(jnp.float32)
        if s.future_frame:
            out["future"] = self.image_head(predicting("future", n)).astype(jnp.float32)
        if s.latent_actions:
            k, c = s.latent_chunk, s.codes_per_transition
            hl = predicting("latents", k * (c + 1)).reshape(b, k, c + 1, -1)[:, :, :c]  # separators are not targets
            out["latents"] = self.latent_head(hl).astype(jnp.float32)
        return out
