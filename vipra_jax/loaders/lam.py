"""The latent action model (`latent`) from the config and from artifacts: `lam_shape` from `latent.model` (and
`data.image_size`), `build_lam` (random init) and `load_lam`, the trained LAM of an artifact (shape from `lam.json`).
"""

from __future__ import annotations

import dataclasses
import json

from flax import nnx

from vipra_jax.artifacts import Artifact
from vipra_jax.config import Config, ConfigError
from vipra_jax.models.lam import LAMShape, LatentActionModel
from vipra_jax.train.params_io import load_npz_model


def lam_shape(cfg: Config) -> LAMShape:
    return LAMShape(image_size=cfg.data.image_size, **dataclasses.asdict(cfg.latent.model))


def build_lam(cfg: Config, seed: int) -> LatentActionModel:
    try:
        return LatentActionModel(lam_shape(cfg), rngs=nnx.Rngs(seed))
    except ValueError as e:
        raise ConfigError(str(e)) from None


def load_lam(art: Artifact) -> LatentActionModel:
    """The trained model of a `latent` artifact."""
    shape = LAMShape(**json.loads(art.file("lam.json").read_text()))  # its keys are the shape's fields
    return load_npz_model(lambda: LatentActionModel(shape, rngs=nnx.Rngs(0)), art.file("params.npz"))
