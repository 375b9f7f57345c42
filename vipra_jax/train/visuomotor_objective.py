"""The visuomotor baseline's objective for `train.state.make_train_step`: augment the frames, then the flow loss.

Batches are (`Observation` of uint8 pixels, `Actions`); the frames become floats in [0, 1] and are augmented inside
the step (`finetune.visuomotor.augment`): "shift" moves frames t-1 and t of a sample by one random shift together
(stacked on the channel axis, so the motion between them is kept), "official" is ViPRA's finetune augmentation
(`data.augment.augment_images`: crop-resize and colour jitter, each image on its own), "none" leaves them.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from vipra_jax.data.augment import augment_images, random_shift
from vipra_jax.models.batch import Actions, Observation
from vipra_jax.models.pixel_encoder import to_unit
from vipra_jax.models.visuomotor_head import VisuomotorHead

AUGMENTS = ("none", "shift", "official")


def augment_pair(key, x, augment: str, shift_pad: int):
    """Augmented frames [B, 2, H, W, 3] in [0, 1] (see the module docstring)."""
    if augment not in AUGMENTS:
        raise ValueError(f"finetune.visuomotor.augment: expected one of {AUGMENTS}, got {augment!r}")
    b, two, h, w, c = x.shape
    if augment == "shift":
        stacked = jnp.moveaxis(x, 1, 3).reshape(b, h, w, two * c)
        return jnp.moveaxis(random_shift(key, stacked, shift_pad).reshape(b, h, w, two, c), 3, 1)
    if augment == "official":
        return augment_images(key, x.reshape(b * two, h, w, c)).reshape(x.shape)
    return x


def make_loss_fn(augment: str, shift_pad: int):
    def loss_fn(model: VisuomotorHead, batch: tuple[Observation, Actions], step, key, frozen):
        del step, frozen
        obs, actions = batch
        k_aug, k_loss = jax.random.split(key)
        pixels = augment_pair(k_aug, to_unit(obs.images), augment, shift_pad)
        return model.compute_loss(k_loss, obs, actions, pixels)

    return loss_fn
