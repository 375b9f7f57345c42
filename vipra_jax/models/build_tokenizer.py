"""The image tokenizer (`tokenizer`) from the config and from artifacts: `tokenizer_shape` from `tokenizer.model`
(and `data.image_size`), the `tokenizer.json` shape file (`tokenizer_shape_dict` / `read_tokenizer_shape`) and
`load_tokenizer`, the trained tokenizer of an artifact.
"""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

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


def tokenizer_shape_dict(shape: TokenizerShape) -> dict:
    return {**shape.__dict__, "levels": list(shape.levels)}


def read_tokenizer_shape(path: Path) -> TokenizerShape:
    d = json.loads(path.read_text())
    return TokenizerShape(**{**d, "levels": tuple(d["levels"])})


def load_tokenizer(art: Artifact) -> VQTokenizer:
    """The trained tokenizer of a `tokenizer` artifact."""
    shape = read_tokenizer_shape(art.file("tokenizer.json"))
    return load_npz_model(lambda: VQTokenizer(shape, rngs=nnx.Rngs(0)), art.file("params.npz"))
