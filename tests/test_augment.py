"""Finetuning's image augmentation (`vipra_jax/data/augment.py`) and its place in the training step."""

import colorsys
import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from flax import nnx

from vipra_jax.data import augment as A
from vipra_jax.loaders.policy import make_head
from vipra_jax.models.batch import Actions, Observation
from vipra_jax.models.transformer import TransformerShape
from vipra_jax.models.video_action_head import ActionShape
from vipra_jax.models.video_model import VideoModelShape
from vipra_jax.models.vq_tokenizer import TokenizerShape, VQTokenizer
from vipra_jax.train.finetune_objective import make_loss_fn, with_augmented_frames

NO_COLOUR = dataclasses.replace(A.AugmentConfig(), colour_p=0.0)


def test_hsv_round_trip_matches_colorsys():
    x = jax.random.uniform(jax.random.key(0), (50, 3))
    hsv = np.asarray(A.rgb_to_hsv(x))
    np.testing.assert_allclose(hsv, [colorsys.rgb_to_hsv(*p) for p in np.asarray(x).tolist()], atol=1e-5)
    np.testing.assert_allclose(np.asarray(A.hsv_to_rgb(jnp.asarray(hsv))), np.asarray(x), atol=1e-5)


def test_the_crop_keeps_09_of_the_area_at_a_random_place_and_stretches_it_back():
    h = 20  # side round(sqrt(0.9) * 20) = 19
    ramp = jnp.tile(jnp.arange(h, dtype=jnp.float32)[None, :, None], (h, 1, 3)) / h  # value = column / 20
    outs = A.augment_images(jax.random.key(0), jnp.stack([ramp] * 16), NO_COLOUR)
    row = np.asarray(outs[:, 5, :, 0]) * h  # input column sampled by each output column
    # output column j samples input column x0 + (j + 0.5) * 19 / 20 - 0.5: slope 19/20, a whole-pixel offset
    slope = np.diff(row[:, 2:-2], axis=1)
    np.testing.assert_allclose(slope, 19 / 20, atol=1e-4)
    x0 = row[:, 2] - (2.5 * 19 / 20 - 0.5)
    np.testing.assert_allclose(x0, np.round(x0), atol=1e-4)
    assert set(np.round(x0).astype(int)) == {0, 1}  # both offsets drawn, image by image
    np.testing.assert_allclose(np.asarray(outs[:, 3]), np.asarray(outs[:, 4]), atol=1e-6)  # constant along y stays
    same = A.augment_images(jax.random.key(0), jnp.stack([ramp] * 16), NO_COLOUR)
    np.testing.assert_array_equal(np.asarray(same), np.asarray(outs))  # a pure function of the key


def test_colour_jitter_fires_half_the_time_within_its_limits():
    x = jax.random.uniform(jax.random.key(1), (400, 8, 8, 3), minval=0.3, maxval=0.7)
    base = dataclasses.replace(A.AugmentConfig(), crop_area=1.0)  # the full frame: no crop
    np.testing.assert_allclose(A.augment_images(jax.random.key(2), x, dataclasses.replace(base, colour_p=0.0)), x)
    # brightness only: one additive shift per image, |b| <= 0.2 (no clipping on values in [0.3, 0.7])
    bright = dataclasses.replace(base, contrast=0.0, hue=0.0, saturation=0.0, value=0.0)
    d = np.asarray(A.augment_images(jax.random.key(2), x, bright) - x).reshape(400, -1)
    np.testing.assert_allclose(d, d[:, :1].repeat(d.shape[1], 1), atol=1e-5)
    assert np.abs(d).max() <= 0.2 + 1e-6 and 0.4 < (np.abs(d[:, 0]) > 1e-6).mean() < 0.6  # p = 0.5
    # hue only: every pixel's hue turns by one angle per image, within +-5/180 of the circle
    hue = dataclasses.replace(base, brightness=0.0, contrast=0.0, saturation=0.0, value=0.0)
    y = A.augment_images(jax.random.key(3), x, hue)
    dh = (np.asarray(A.rgb_to_hsv(y)[..., 0] - A.rgb_to_hsv(x)[..., 0]) + 0.5) % 1.0 - 0.5
    dh = dh.reshape(400, -1)
    coloured = np.asarray(A.rgb_to_hsv(x)[..., 1]).reshape(400, -1) > 0.05  # hue is defined
    angle = np.array([np.median(r[m]) for r, m in zip(dh, coloured, strict=True)])
    assert np.abs(dh - angle[:, None])[coloured].max() < 1e-4
    assert np.abs(angle).max() <= 5 / 180 + 1e-4 and 0.4 < (np.abs(angle) > 1e-6).mean() < 0.6
    full = np.asarray(A.augment_images(jax.random.key(4), x, base))
    assert full.min() >= 0 and full.max() <= 1


def _tokenizer_and_video() -> tuple[VQTokenizer, VideoModelShape]:
    """A 16 px frozen tokenizer (4 tokens a frame) and a one-layer video model over its codes."""
    tok = VQTokenizer(TokenizerShape(image_size=16, channels=8, downsample=8, levels=(4, 4)), rngs=nnx.Rngs(0))
    video = VideoModelShape(
        TransformerShape(width=32, depth=1, heads=2, kv_heads=2, mlp_dim=64),
        "minilm",
        0,
        text_len=4,
        image_codes=16,
        image_tokens=4,
        latent_codes=8,
        codes_per_transition=4,
        latent_chunk=14,
    )
    return tok, video


def test_the_augmented_step_tokenises_the_augmented_frames_with_the_frozen_tokenizer():
    tok, video = _tokenizer_and_video()
    model = make_head(video, ActionShape(future_frame_loss=True, dropout=0.0), rngs=nnx.Rngs(0))
    r = np.random.default_rng(0)
    images = r.integers(0, 256, (3, 2, 16, 16, 3), dtype=np.uint8)
    future = r.integers(0, 256, (3, 16, 16, 3), dtype=np.uint8)
    obs = Observation.from_dict(
        {
            "text_features": jnp.asarray(r.normal(size=(3, 4, 384)), jnp.float32),
            "text_valid": jnp.ones((3, 4), bool),
            "images": images,
            "future_images": future,
        }
    )
    actions = Actions(jnp.asarray(r.normal(size=(3, 14, 7)), jnp.float32))
    graphdef, state = nnx.split(tok)
    seen = {}

    def inner(model, b, step, key, frozen):
        seen["obs"], seen["actions"] = b
        return jnp.float32(0), {}

    key = jax.random.key(3)
    with_augmented_frames(inner, graphdef)(model, (obs, actions), 0, key, state)
    got = seen["obs"]
    assert got.images is None and got.future_images is None and seen["actions"] is actions
    assert got.frames.shape == (3, 2, 4) and got.future.shape == (3, 4)
    # the tokens are those of the augmented pixels, with the key the wrapper splits off
    x = jnp.concatenate([images.reshape(6, 16, 16, 3), future]).astype(jnp.float32) / 255
    want = tok.tokenize(A.augment_images(jax.random.split(key)[0], x)).reshape(9, -1)
    np.testing.assert_array_equal(np.asarray(got.frames).reshape(6, -1), np.asarray(want[:6]))
    np.testing.assert_array_equal(np.asarray(got.future), np.asarray(want[6:]))
    plain = tok.tokenize(x).reshape(9, -1)
    assert not np.array_equal(np.asarray(plain), np.asarray(want))  # augmentation changed some tokens
    # and the real loss runs on them: finite, with the +SP3 future-frame term
    loss, m = with_augmented_frames(make_loss_fn(), graphdef)(model, (obs, actions), 0, key, state)
    assert np.isfinite(float(loss)) and {"fm", "ce/future"} <= set(m)


def test_a_policy_with_a_pixel_encoder_reads_the_same_augmented_frames_as_uint8():
    images = np.random.default_rng(1).integers(0, 256, (3, 2, 16, 16, 3), dtype=np.uint8)
    model, (obs, actions), graphdef, state, inner, seen = _pixel_policy_batch(images, 1)
    tok = nnx.merge(graphdef, state)

    key = jax.random.key(5)
    with_augmented_frames(inner, graphdef)(model, (obs, actions), 0, key, state)
    got = seen["obs"]
    x = A.augment_images(jax.random.split(key)[0], jnp.asarray(images.reshape(6, 16, 16, 3), jnp.float32) / 255)
    assert got.images.dtype == jnp.uint8 and got.images.shape == (3, 2, 16, 16, 3)
    # the pixels are the augmented ones the tokens were made from, rounded to uint8
    np.testing.assert_array_equal(np.asarray(got.images).reshape(6, 16, 16, 3), np.round(np.asarray(x) * 255))
    np.testing.assert_array_equal(np.asarray(got.frames).reshape(6, -1), np.asarray(tok.tokenize(x).reshape(6, -1)))
    assert not np.array_equal(np.asarray(got.images), images)  # augmented, not the raw frames
    loss, _ = with_augmented_frames(make_loss_fn(), graphdef)(model, (obs, actions), 0, key, state)
    assert np.isfinite(float(loss))


def test_together_gives_a_samples_frames_one_draw_and_each_gives_every_image_its_own():
    r = np.random.default_rng(2)
    same = r.uniform(size=(2, 16, 16, 3)).astype(np.float32)  # two samples, each one image repeated
    # [t-1, t of sample 0, t-1, t of sample 1, future of sample 0, future of sample 1]
    x = jnp.asarray(np.concatenate([np.repeat(same, 2, axis=0), same]))
    key = jax.random.key(7)
    from vipra_jax.train.finetune_objective import augment_keys

    together = np.asarray(A.augment_with_keys(augment_keys(key, 2, True, "together"), x))
    for s in range(2):
        np.testing.assert_array_equal(together[2 * s], together[2 * s + 1])  # frames t-1 and t alike
        np.testing.assert_array_equal(together[2 * s], together[4 + s])  # and the future frame
        assert not np.allclose(together[2 * s], same[s])  # augmented
    assert not np.allclose(together[0], together[2])  # two samples, two draws (their images differ anyway)
    k0 = augment_keys(key, 2, True, "together")
    assert not np.array_equal(jax.random.key_data(k0[0]), jax.random.key_data(k0[2]))
    each = np.asarray(A.augment_with_keys(augment_keys(key, 2, True, "each"), x))
    # at 16 px the crop has 4 places and each colour transform fires half the time, so count over many samples
    many = jnp.asarray(np.repeat(r.uniform(size=(16, 16, 16, 3)).astype(np.float32), 2, axis=0))
    pairs = np.asarray(A.augment_with_keys(augment_keys(key, 16, False, "each"), many)).reshape(16, 2, -1)
    assert sum(not np.array_equal(a, b) for a, b in pairs) >= 12
    # `each` is the official loader's draw, unchanged: augment_images with the same key
    np.testing.assert_array_equal(each, np.asarray(A.augment_images(key, x)))
    assert augment_keys(key, 3, False, "together").shape == (6,)
    with pytest.raises(ValueError, match=r"augment_frames: expected one of \('each', 'together'\), got 'pairs'"):
        augment_keys(key, 2, False, "pairs")


def test_the_step_with_augment_frames_together_keeps_still_frames_still():
    """Frames t-1 and t of a still arm are one image: augmented together they stay one image (zero motion) and give
    the same tokens; augmented each on its own they usually do not."""
    still = np.random.default_rng(3).integers(0, 256, (4, 1, 16, 16, 3), dtype=np.uint8)
    model, (obs, actions), graphdef, state, inner, seen = _pixel_policy_batch(np.repeat(still, 2, axis=1), 3)
    key = jax.random.key(11)
    with_augmented_frames(inner, graphdef, frames="together")(model, (obs, actions), 0, key, state)
    got = np.asarray(seen["obs"].images)
    np.testing.assert_array_equal(got[:, 0], got[:, 1])
    np.testing.assert_array_equal(np.asarray(seen["obs"].frames[:, 0]), np.asarray(seen["obs"].frames[:, 1]))
    assert not np.array_equal(got[:, 0], still[:, 0])
    with_augmented_frames(inner, graphdef, frames="each")(model, (obs, actions), 0, key, state)
    got = np.asarray(seen["obs"].images)
    assert sum(not np.array_equal(got[i, 0], got[i, 1]) for i in range(4)) >= 3
    loss, _ = with_augmented_frames(make_loss_fn(), graphdef, frames="together")(model, (obs, actions), 0, key, state)
    assert np.isfinite(float(loss))
    with pytest.raises(ValueError, match="finetune.augment_frames"):
        with_augmented_frames(make_loss_fn(), graphdef, frames="both")


def test_the_shift_style_moves_a_samples_frames_by_one_integer_offset_and_changes_no_colour():
    images = np.random.default_rng(4).integers(0, 256, (4, 2, 16, 16, 3), dtype=np.uint8)
    model, (obs, actions), graphdef, state, inner, seen = _pixel_policy_batch(images, 4)

    def offsets(src, got, pad):
        """The (dy, dx) in [-pad, pad] that maps src to got with the border repeated, or None."""
        padded = np.pad(src, ((pad, pad), (pad, pad), (0, 0)), mode="edge")
        hits = [
            (y, x)
            for y in range(2 * pad + 1)
            for x in range(2 * pad + 1)
            if np.array_equal(padded[y : y + 16, x : x + 16], got)
        ]
        return hits[0] if hits else None

    key = jax.random.key(13)
    wrapped = with_augmented_frames(inner, graphdef, frames="together", style="shift", shift_pad=3)
    wrapped(model, (obs, actions), 0, key, state)
    got = np.asarray(seen["obs"].images)
    moved = []
    for i in range(4):
        a, b = offsets(images[i, 0], got[i, 0], 3), offsets(images[i, 1], got[i, 1], 3)
        assert a is not None and a == b, (i, a, b)  # a pure shift (no colour), the same for both frames
        moved.append(a)
    assert len(set(moved)) > 1  # samples draw their own offsets
    with_augmented_frames(inner, graphdef, frames="each", style="shift", shift_pad=3)(
        model, (obs, actions), 0, key, state
    )
    got = np.asarray(seen["obs"].images)
    pairs = [(offsets(images[i, 0], got[i, 0], 3), offsets(images[i, 1], got[i, 1], 3)) for i in range(4)]
    assert all(a is not None and b is not None for a, b in pairs) and any(a != b for a, b in pairs)
    # pad 0 leaves the frames as they are
    with_augmented_frames(inner, graphdef, style="shift", shift_pad=0)(model, (obs, actions), 0, key, state)
    np.testing.assert_array_equal(np.asarray(seen["obs"].images), images)
    with pytest.raises(ValueError, match="finetune.augment_style: expected one of"):
        with_augmented_frames(inner, graphdef, style="crop")
    with pytest.raises(ValueError, match="finetune.augment_shift_pad: expected >= 0 pixels, got -1"):
        with_augmented_frames(inner, graphdef, style="shift", shift_pad=-1)


def _pixel_policy_batch(images: np.ndarray, seed: int):
    """A pixel-encoder policy, a batch of `images` uint8 [B, 2, 16, 16, 3] (frames t-1, t) and a spy loss that keeps
    the observation the step hands it: (model, batch, tokenizer graphdef, its state, spy, seen)."""
    tok, video = _tokenizer_and_video()
    action = ActionShape(dropout=0.0, pixel_encoder="resnet", pixel_widths=(8,), pixel_keypoints=2, pixel_tokens=2)
    model = make_head(video, action, rngs=nnx.Rngs(0))
    r = np.random.default_rng(seed)
    b = images.shape[0]
    obs = Observation.from_dict(
        {
            "text_features": jnp.asarray(r.normal(size=(b, 4, 384)), jnp.float32),
            "text_valid": jnp.ones((b, 4), bool),
            "images": images,
        }
    )
    actions = Actions(jnp.asarray(r.normal(size=(b, 14, 7)), jnp.float32))
    graphdef, state = nnx.split(tok)
    seen = {}

    def spy(model, batch, step, key, frozen):
        seen["obs"] = batch[0]
        return jnp.float32(0), {}

    return model, (obs, actions), graphdef, state, spy, seen


def test_augment_tokens_false_keeps_the_batchs_tokens_and_augments_only_the_pixels():
    """`finetune.augment_tokens false`: the tokens the policy reads are the batch's own (the un-augmented frames',
    as validation and the loop see them); the pixel encoder's frames are augmented as with true."""
    images = np.random.default_rng(5).integers(0, 256, (4, 2, 16, 16, 3), dtype=np.uint8)
    model, (obs, actions), graphdef, state, inner, seen = _pixel_policy_batch(images, 5)
    own = np.random.default_rng(6).integers(0, 16, (4, 2, 4)).astype(np.int32)
    obs = obs.replace(frames=jnp.asarray(own))
    key = jax.random.key(17)
    with_augmented_frames(inner, graphdef, tokens=False)(model, (obs, actions), 0, key, state)
    kept = seen["obs"]
    np.testing.assert_array_equal(np.asarray(kept.frames), own)
    with_augmented_frames(inner, graphdef)(model, (obs, actions), 0, key, state)
    retokenised = seen["obs"]
    # the pixels are augmented with the same draw either way; only the tokens differ
    np.testing.assert_array_equal(np.asarray(kept.images), np.asarray(retokenised.images))
    assert not np.array_equal(np.asarray(kept.images), images)
    assert not np.array_equal(np.asarray(retokenised.frames), own)
    loss, _ = with_augmented_frames(make_loss_fn(), graphdef, tokens=False)(model, (obs, actions), 0, key, state)
    assert np.isfinite(float(loss))
    # a policy without a pixel encoder would be augmented nowhere
    tok, video = _tokenizer_and_video()
    tokens_only = make_head(video, ActionShape(dropout=0.0), rngs=nnx.Rngs(0))
    with pytest.raises(ValueError, match="finetune.augment_tokens: false, but the policy reads no pixels"):
        with_augmented_frames(inner, graphdef, tokens=False)(tokens_only, (obs, actions), 0, key, state)
