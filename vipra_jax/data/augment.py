"""Image augmentation of finetuning frames, on device: the official finetune preprocessor's three transforms.

The official data loader (`img_aug=True`, albumentations) applies to every image on its own, frames t-1 and t and
the future frame alike:
- `RandomResizedCrop(scale=(0.9, 0.9), ratio=(1, 1))`: a square of 0.9 of the area at a uniform random place,
  resized back to the full frame (bilinear);
- `RandomBrightnessContrast(0.2, 0.2)`, p = 0.5: x * (1 + c) + b, c and b uniform in +-0.2 (b in units of the
  maximum value), clipped;
- `HueSaturationValue(5, 20, 20)`, p = 0.5: in OpenCV's uint8 HSV (hue in [0, 180), saturation and value in
  [0, 255]) hue += U(+-5) (mod 180), saturation += U(+-20), value += U(+-20), clipped.
Images here are float in [0, 1]; the shifts are scaled to that range. Evaluation never augments.
`augment_with_keys` draws one transform a key, so the images of one sample can share a draw
(`finetune.augment_frames together`: frames t-1, t and the future frame cropped and coloured alike).

`random_shift` is the other policies' usual augmentation (DrQ, Diffusion Policy's random crop): pad by `pad` pixels
with the border repeated, crop back to H x W at a uniform random offset; the visuomotor baseline's default.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import jax
import jax.numpy as jnp
from jaxtyping import Array, Float


@dataclass(frozen=True)
class AugmentConfig:
    crop_area: float = 0.9  # fraction of the frame's area kept by the square crop (1: no crop)
    brightness: float = 0.2
    contrast: float = 0.2
    colour_p: float = 0.5  # probability of each colour transform (brightness/contrast; hue/saturation/value)
    hue: float = 5 / 180  # fraction of the hue circle
    saturation: float = 20 / 255
    value: float = 20 / 255


def rgb_to_hsv(rgb: Float[Array, "... 3"]) -> Float[Array, "... 3"]:
    """RGB in [0, 1] -> HSV, hue as a fraction of the circle in [0, 1)."""
    r, g, b = rgb[..., 0], rgb[..., 1], rgb[..., 2]
    v = jnp.max(rgb, axis=-1)
    delta = v - jnp.min(rgb, axis=-1)
    s = jnp.where(v > 0, delta / jnp.where(v > 0, v, 1.0), 0.0)
    safe = jnp.where(delta > 0, delta, 1.0)
    h = jnp.where(v == r, (g - b) / safe, jnp.where(v == g, 2.0 + (b - r) / safe, 4.0 + (r - g) / safe))
    h = jnp.where(delta > 0, (h / 6.0) % 1.0, 0.0)
    return jnp.stack([h, s, v], axis=-1)


def hsv_to_rgb(hsv: Float[Array, "... 3"]) -> Float[Array, "... 3"]:
    h, s, v = hsv[..., 0], hsv[..., 1], hsv[..., 2]
    k = (jnp.array([5.0, 3.0, 1.0]) + h[..., None] * 6.0) % 6.0
    return v[..., None] - v[..., None] * s[..., None] * jnp.clip(jnp.minimum(k, 4.0 - k), 0.0, 1.0)


def random_resized_crop(key: Array, image: Float[Array, "H W C"], area: float) -> Float[Array, "H W C"]:
    """A square crop of `area` of the frame at a uniform random integer offset, resized back to H x W."""
    h, w, _ = image.shape
    side = min(h, w, max(1, round(math.sqrt(area * h * w))))
    ky, kx = jax.random.split(key)
    y0 = jax.random.randint(ky, (), 0, h - side + 1)
    x0 = jax.random.randint(kx, (), 0, w - side + 1)
    scale = jnp.array([h / side, w / side], jnp.float32)
    # output pixel i samples input coordinate (i + 0.5) / scale - 0.5 + offset: the crop stretched to the frame
    translation = -jnp.stack([y0, x0]).astype(jnp.float32) * scale
    return jax.image.scale_and_translate(image, image.shape, (0, 1), scale, translation, "linear", antialias=False)


def colour_jitter(key: Array, image: Float[Array, "H W 3"], cfg: AugmentConfig) -> Float[Array, "H W 3"]:
    k_bc, k_b, k_c, k_hsv, k_h, k_s, k_v = jax.random.split(key, 7)
    brightness = jax.random.uniform(k_b, (), minval=-cfg.brightness, maxval=cfg.brightness)
    contrast = jax.random.uniform(k_c, (), minval=-cfg.contrast, maxval=cfg.contrast)
    jittered = jnp.clip(image * (1 + contrast) + brightness, 0.0, 1.0)
    image = jnp.where(jax.random.bernoulli(k_bc, cfg.colour_p), jittered, image)
    shift = jnp.stack(
        [
            jax.random.uniform(k_h, (), minval=-cfg.hue, maxval=cfg.hue),
            jax.random.uniform(k_s, (), minval=-cfg.saturation, maxval=cfg.saturation),
            jax.random.uniform(k_v, (), minval=-cfg.value, maxval=cfg.value),
        ]
    )
    hsv = rgb_to_hsv(image) + shift
    hsv = jnp.stack([hsv[..., 0] % 1.0, jnp.clip(hsv[..., 1], 0, 1), jnp.clip(hsv[..., 2], 0, 1)], axis=-1)
    return jnp.where(jax.random.bernoulli(k_hsv, cfg.colour_p), hsv_to_rgb(hsv), image)


def augment_images(
    key: Array, images: Float[Array, "N H W 3"], cfg: AugmentConfig = AugmentConfig()
) -> Float[Array, "N H W 3"]:
    """Crop-resize then colour-jitter every image on its own (one key each), images in [0, 1]."""
    return augment_with_keys(jax.random.split(key, images.shape[0]), images, cfg)


def augment_with_keys(
    keys: Array, images: Float[Array, "N H W 3"], cfg: AugmentConfig = AugmentConfig()
) -> Float[Array, "N H W 3"]:
    """Crop-resize then colour-jitter image i with keys[i]: images given the same key get the same crop and colours
    (the frames of one sample, so the motion between them survives)."""

    def one(k, image):
        k_crop, k_colour = jax.random.split(k)
        return colour_jitter(k_colour, random_resized_crop(k_crop, image, cfg.crop_area), cfg)

    return jax.vmap(one)(keys, images)


def random_shift(key: Array, images: Float[Array, "N H W C"], pad: int) -> Float[Array, "N H W C"]:
    """Each image shifted by its own uniform integer offset in [-pad, pad] per axis, the border repeated (stack
    frames on the channel axis to shift them together)."""
    return shift_with_keys(jax.random.split(key, images.shape[0]), images, pad)


def shift_with_keys(keys: Array, images: Float[Array, "N H W C"], pad: int) -> Float[Array, "N H W C"]:
    """Image i shifted by the offset keys[i] draws (`random_shift`): images given the same key move together."""
    if pad == 0:
        return images
    _, h, w, _ = images.shape

    def one(k, image):
        padded = jnp.pad(image, ((pad, pad), (pad, pad), (0, 0)), mode="edge")
        y0, x0 = jax.random.randint(k, (2,), 0, 2 * pad + 1)
        return jax.lax.dynamic_slice(padded, (y0, x0, 0), (h, w, image.shape[-1]))

    return jax.vmap(one)(keys, images)
