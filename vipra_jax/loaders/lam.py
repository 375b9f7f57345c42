"""The latent action model (`latent`) from the config and from artifacts: `lam_shape` from `latent.model` (and
`data.image_size`), `build_lam` (random init), `build_trained_module` (the LAM, or with action supervision the LAM
and its action head) and `load_lam`, the trained LAM of an artifact (shape from `lam.json`).
"""

from __future__ import annotations

import dataclasses
import json

from flax import nnx

from vipra_jax.artifacts import Artifact
from vipra_jax.config import Config, ConfigError
from vipra_jax.models.lam import LAMShape, LatentActionModel
from vipra_jax.models.lam_action_head import ActionHead, ActionHeadShape, SupervisedLAM
from vipra_jax.train.params_io import load_npz_model


def lam_shape(cfg: Config) -> LAMShape:
    return LAMShape(image_size=cfg.data.image_size, **dataclasses.asdict(cfg.latent.model))


def build_lam(cfg: Config, seed: int) -> LatentActionModel:
    try:
        return LatentActionModel(lam_shape(cfg), rngs=nnx.Rngs(seed))
    except ValueError as e:
        raise ConfigError(str(e)) from None


ACTION_HEAD_SEED = 1_000_003  # offsets the seed of the action head's init (and of the stage's labelled clips)


def build_trained_module(cfg: Config, seed: int, action_dim: int) -> LatentActionModel | SupervisedLAM:
    """What the latent stage trains: the LAM (`build_lam`, the same weights), and with `latent.action_weight` > 0
    a `SupervisedLAM` with an action head of `action_dim` outputs beside it."""
    lam = build_lam(cfg, seed)
    if cfg.latent.action_weight <= 0:
        return lam
    s = lam.shape
    try:
        shape = ActionHeadShape(s.codes_per_transition * s.quant_dim, action_dim, cfg.latent.action_hidden)
    except ValueError as e:
        raise ConfigError(str(e)) from None
    return SupervisedLAM(lam, ActionHead(shape, rngs=nnx.Rngs(seed + ACTION_HEAD_SEED)))


def load_lam(art: Artifact) -> LatentActionModel:
    """The trained model of a `latent` artifact."""
    shape = LAMShape(**json.loads(art.file("lam.json").read_text()))  # its keys are the shape's fields
    return load_npz_model(lambda: LatentActionModel(shape, rngs=nnx.Rngs(0)), art.file("params.npz"))
