"""The image tokenizer (`tokenizer`) from the config and from artifacts: `tokenizer_shape` from `tokenizer.model`
(and `data.image_size`) and `load_tokenizer`, the trained tokenizer of an artifact (its shape file `tokenizer.json`
is `TokenizerShape.to_json` / `from_json`, models/vq_tokenizer.py).
"""

from __future__ import annotations

import dataclasses

from flax import nnx

from vipra_jax.artifacts import Artifact
from vipra_jax.config import Config, ConfigError
from vipra_jax.models.vq_tokenizer import TokenizerShape, VQTokenizer
from vipra_jax.train.params_io import load_npz_model


def tokenizer_shape(cfg: Config) -> TokenizerShape:
    try:
        return TokenizerShape(image_size=cfg.data.image_size, **dataclasses.asdict(cfg.tokenizer.model))
    except ValueError as e:
        raise ConfigError(str(e)) from None


def load_tokenizer(art: Artifact) -> VQTokenizer:
    """The trained tokenizer of a `tokenizer` artifact."""
    shape = TokenizerShape.from_json(art.file("tokenizer.json").read_text())
    return load_npz_model(lambda: VQTokenizer(shape, rngs=nnx.Rngs(0)), art.file("params.npz"))
