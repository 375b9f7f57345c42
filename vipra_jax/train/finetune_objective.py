"""The finetuning objective for `train.state.make_train_step`: the policy model's own `compute_loss`.

Batches are (`Observation`, `Actions`) pairs (`models.batch`); the head (flow matching or action bins, + SP3) defines
the loss. `with_augmented_frames` wraps it for `finetune.augment`: the observation then carries pixels, augmented
and tokenised by the frozen image tokenizer inside the step (and kept, augmented, for a policy whose
`finetune.model.pixel_encoder` reads them).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from flax import nnx

from vipra_jax.data.augment import AugmentConfig, augment_with_keys, shift_with_keys
from vipra_jax.models.batch import Actions, Observation
from vipra_jax.models.video_action_head import VideoActionHead


def make_loss_fn():
    def loss_fn(model: VideoActionHead, batch: tuple[Observation, Actions], step, key, frozen):
        del step, frozen
        obs, actions = batch
        return model.compute_loss(key, obs, actions)

    return loss_fn


AUGMENT_FRAMES = ("each", "together")
AUGMENT_STYLES = ("official", "shift")


def augment_keys(key, batch: int, future: bool, frames: str):
    """One key an image of [frames t-1, t of every sample, then every sample's future frame]: `each` draws every
    image's own (the official loader), `together` gives a sample's images one draw, so the motion between frame
    t-1 and t (and on to the future frame) is not mixed with two different crops."""
    if frames not in AUGMENT_FRAMES:
        raise ValueError(f"finetune.augment_frames: expected one of {AUGMENT_FRAMES}, got {frames!r}")
    if frames == "each":
        return jax.random.split(key, batch * (3 if future else 2))
    per_sample = jax.random.split(key, batch)
    keys = [jnp.repeat(per_sample, 2, axis=0)] + ([per_sample] if future else [])
    return jnp.concatenate(keys)


def with_augmented_frames(
    loss_fn,
    tokenizer_graphdef: nnx.GraphDef,
    cfg: AugmentConfig | None = None,
    frames: str = "each",
    style: str = "official",
    shift_pad: int = 4,
    tokens: bool = True,
):
    """`loss_fn` on observations of pixels: `images` uint8 [B, 2, H, W, 3] (frames t-1, t) and, where present (+SP3),
    `future_images` [B, H, W, 3]; the images are augmented (`data.augment`; `style` official: crop-resize and colour
    jitter, shift: an integer shift of up to `shift_pad` px, the visuomotor baseline's; `frames`: each image its own
    draw, or a sample's images one, `augment_keys`), then tokenised by the frozen tokenizer, whose weights come as
    the step's `frozen` argument (never optimised), into `frames` / `future`. With `tokens` false the batch's own
    tokens (the un-augmented frames', as validation and the loop see them) stay, and only the pixels a pixel encoder
    reads (frames t-1, t) are augmented."""
    cfg = cfg or AugmentConfig()
    if frames not in AUGMENT_FRAMES:
        raise ValueError(f"finetune.augment_frames: expected one of {AUGMENT_FRAMES}, got {frames!r}")
    if style not in AUGMENT_STYLES:
        raise ValueError(f"finetune.augment_style: expected one of {AUGMENT_STYLES}, got {style!r}")
    if shift_pad < 0:
        raise ValueError(f"finetune.augment_shift_pad: expected >= 0 pixels, got {shift_pad}")

    def wrapped(model: VideoActionHead, batch: tuple[Observation, Actions], step, key, frozen):
        obs, actions = batch
        k_aug, k_loss = jax.random.split(key)
        if not (tokens or model.reads_pixels):
            raise ValueError("finetune.augment_tokens: false, but the policy reads no pixels: nothing is augmented")
        b = obs.images.shape[0]
        future = tokens and obs.future_images is not None  # un-augmented tokens: the future frame's stay too
        pixels = [obs.images.reshape(b * 2, *obs.images.shape[2:])] + ([obs.future_images] if future else [])
        keys = augment_keys(k_aug, b, future, frames)
        x = jnp.concatenate(pixels).astype(jnp.float32) / 255.0
        x = augment_with_keys(keys, x, cfg) if style == "official" else shift_with_keys(keys, x, shift_pad)
        if tokens:  # the frozen tokenizer, only where the step tokenises
            tokenizer = nnx.merge(tokenizer_graphdef, frozen)
            ids = jax.lax.stop_gradient(tokenizer.tokenize(x)).reshape(x.shape[0], -1).astype(jnp.int32)
            obs = obs.replace(frames=ids[: 2 * b].reshape(b, 2, -1), future=ids[2 * b :] if future else obs.future)
        # a policy with a pixel encoder reads the same augmented frames t-1, t beside their tokens, as uint8 pixels
        # like the loop's frames (their rounding is below the tokenizer's and the encoder's resolution)
        pixels = jnp.round(x[: 2 * b] * 255.0).astype(jnp.uint8).reshape(obs.images.shape)
        obs = obs.replace(images=pixels if model.reads_pixels else None, future_images=None)
        return loss_fn(model, (obs, actions), step, k_loss, None)

    return wrapped
