"""The video model (`pretrain`) from the config and from artifacts: `transformer_shape` and `video_shape` from
`pretrain.model` (field for field: an architecture field is declared once, in the config, and in the shape it sizes),
`build_video_model` (random or HF LLaMA init), `model.json` (`video_shape_to_json` / `video_shape_from_json`) and
`load_pretrained`. Stages, evaluations and benchmarks all build and load the video model through here. The image
tokenizer and the LAM have their own build modules, so that a stage's code version covers only the models it uses.
"""

from __future__ import annotations

import dataclasses
import json

from flax import nnx

from vipra_jax.artifacts import Artifact
from vipra_jax.config import Config, ConfigError
from vipra_jax.models.hf_llama import load_hf_llama
from vipra_jax.models.text import BPETokenizer
from vipra_jax.models.transformer import TransformerShape
from vipra_jax.models.video_model import VideoModel, VideoModelShape
from vipra_jax.train.params_io import load_npz_model
from vipra_jax.train.snapshots import weights_name


def _split_video_model(cfg: Config) -> tuple[dict, dict]:
    """`pretrain.model` as (the TransformerShape fields, the VideoModelShape fields); `bpe_vocab` sizes the BPE that
    is trained, not the model, whose text vocabulary is the trained BPE's."""
    m = dataclasses.asdict(cfg.pretrain.model)
    del m["bpe_vocab"]
    names = {f.name for f in dataclasses.fields(TransformerShape)}
    return {k: v for k, v in m.items() if k in names}, {k: v for k, v in m.items() if k not in names}


def transformer_shape(cfg: Config) -> TransformerShape:
    try:
        return TransformerShape(**_split_video_model(cfg)[0])
    except ConfigError:
        raise
    except ValueError as e:
        raise ConfigError(f"pretrain.model: {e}") from None


def check_pixel_layout(section: str, widths, groups: int) -> None:
    """A pixel encoder's GroupNorm groups divide every stage width (`section`: `pretrain.model` or
    `finetune.model`, named in the error)."""
    bad = [w for w in widths if w % groups]
    if bad:
        raise ConfigError(
            f"{section}.pixel_groups: {groups} does not divide pixel_widths entry {bad[0]} "
            "(every entry of pixel_widths must be a multiple of it)"
        )


def video_shape(
    cfg: Config, text_vocab: int, image_codes: int, image_tokens: int, latent_codes: int, codes: int
) -> VideoModelShape:
    """`pretrain.model`'s video model over these vocabularies (BPE, image tokenizer, LAM codebook)."""
    m = cfg.pretrain.model
    if not 1 <= m.latent_chunk <= cfg.data.horizon:
        raise ConfigError(
            f"pretrain.model.latent_chunk: expected 1..data.horizon={cfg.data.horizon}, got {m.latent_chunk}"
        )
    if m.text_len < 2:
        raise ConfigError(f"pretrain.model.text_len: expected >= 2, got {m.text_len}")
    if m.pixel_encoder != "none":
        check_pixel_layout("pretrain.model", m.pixel_widths, m.pixel_groups)
    return VideoModelShape(
        transformer=transformer_shape(cfg),
        **_split_video_model(cfg)[1],
        text_vocab=text_vocab,
        image_codes=image_codes,
        image_tokens=image_tokens,
        latent_codes=latent_codes,
        codes_per_transition=codes,
    )


def video_shape_to_json(shape: VideoModelShape) -> bytes:
    """`model.json`: without the pixel fields when there is no pixel encoder (the file it was before them)."""
    d = dataclasses.asdict(shape)
    if shape.pixels is None:
        d = {k: v for k, v in d.items() if not k.startswith("pixel_")}
    return json.dumps(d, indent=1, sort_keys=True).encode()


def video_shape_from_json(text: str) -> VideoModelShape:
    """The shape of a `model.json` (`video_shape_to_json`'s, with or without the pixel fields)."""
    d = json.loads(text)
    return VideoModelShape(**{**d, "transformer": TransformerShape(**d["transformer"])})


def build_video_model(cfg: Config, shape: VideoModelShape, seed: int) -> VideoModel:
    """Random init from `seed`, then `pretrain.init_from`'s HF LLaMA decoder (and its embeddings and head, where the
    BPE vocabulary matches) if set."""
    model = VideoModel(shape, rngs=nnx.Rngs(seed))
    if cfg.pretrain.init_from:
        extras = load_hf_llama(model.transformer, cfg.pretrain.init_from)
        head = extras.get("lm_head")
        if shape.text_encoder == "bpe" and head is not None and head.shape == model.text_head.kernel.shape[::-1]:
            model.text_head.kernel[...] = head.T
            model.text_embed.embedding[...] = extras["embed_tokens"]
    return model


def load_pretrained(art: Artifact, step: int = 0) -> tuple[VideoModel, BPETokenizer | None]:
    """The trained model of a `pretrain` artifact (its snapshot at `step` of `pretrain.run.snapshot_steps`, 0: the
    final weights) and its BPE text tokenizer (None with MiniLM)."""
    shape = video_shape_from_json(art.file("model.json").read_text())
    weights = art.file(weights_name(art, step, "finetune.pretrain_step"))
    model = load_npz_model(lambda: VideoModel(shape, rngs=nnx.Rngs(0)), weights)
    bpe = BPETokenizer(art.file("text_tokenizer.json").read_text()) if shape.text_encoder == "bpe" else None
    return model, bpe
