"""The LAM's layout options: position-free latents (time padding, quantised deltas), the residual decoder that
starts at the copy, and the changed-pixel loss weight."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from flax import nnx

from vipra_jax.models.lam import LAMShape, LatentActionModel, LossWeights, reconstruction_loss

SHAPE = LAMShape(image_size=32, patch_size=8, dim=32, heads=2, dim_head=16, code_grid=2, enc_depth=2, dec_depth=1)


def _still_clips(n=3, t=6, seed=0):
    """Clips of one random frame repeated `t` times: [n, t, 32, 32, 3] in [0, 1]."""
    frame = jax.random.uniform(jax.random.key(seed), (n, 1, 32, 32, 3))
    return jnp.repeat(frame, t, axis=1)


def _spread_over_index(model, clips):
    """Largest difference between a still clip's latents at two transition indices."""
    z = model.encode(clips)  # [B, T-1, C, Q]
    return float(jnp.abs(z - z[:, :1]).max()), float(jnp.abs(z).max())


@pytest.mark.parametrize(
    "time_padding,delta", [("none", False), ("replicate", False), ("none", True), ("replicate", True)]
)
def test_a_position_free_latent_is_the_same_at_every_transition_index_of_a_still_clip(time_padding, delta):
    model = LatentActionModel(
        dataclasses.replace(SHAPE, time_padding=time_padding, quantize_delta=delta), rngs=nnx.Rngs(1)
    )
    spread, scale = _spread_over_index(model, _still_clips())
    assert spread < 1e-5 * max(scale, 1.0)
    assert scale > 1e-2 or delta  # a still clip's deltas are zero, so their latent is the convs' biases (0 at init)
    codes = np.asarray(model.infer_codes(_still_clips()))
    assert (codes == codes[:, :1]).all()


def test_the_official_zero_padding_makes_a_still_clips_latent_depend_on_its_index():
    model = LatentActionModel(SHAPE, rngs=nnx.Rngs(1))  # time_padding "zeros", frame t+1's tokens
    spread, scale = _spread_over_index(model, _still_clips())
    assert spread > 0.05 * scale


def test_quantised_deltas_of_a_still_clip_equal_those_of_any_other_still_clip():
    """With deltas, a still transition's latent is the model's response to zero change: the same for every scene."""
    model = LatentActionModel(dataclasses.replace(SHAPE, time_padding="none", quantize_delta=True), rngs=nnx.Rngs(1))
    a, b = model.encode(_still_clips(seed=0)), model.encode(_still_clips(seed=5))
    np.testing.assert_allclose(np.asarray(a), np.asarray(b), atol=1e-5)


@pytest.mark.parametrize("context", ["clip", "previous"])
def test_the_residual_decoder_outputs_the_copy_of_frame_t_at_init(context):
    shape = dataclasses.replace(SHAPE, residual_decoder=True, decoder_context=context)
    model = LatentActionModel(shape, rngs=nnx.Rngs(0))
    frames = jax.random.uniform(jax.random.key(3), (2, 4, 32, 32, 3))
    # jitted: run eagerly, every primitive of the forward and backward pass would be a program of its own
    reconstruct = nnx.jit(lambda m, f: m(f)[0])
    recon = reconstruct(model, frames)
    np.testing.assert_array_equal(np.asarray(recon), np.asarray(frames[:, :-1]))
    official = LatentActionModel(dataclasses.replace(shape, residual_decoder=False), rngs=nnx.Rngs(0))
    assert float(jnp.abs(reconstruct(official, frames) - frames[:, :-1]).mean()) > 0.05
    # ... and it is no constant: the correction head gets gradient at once (differentiated alone: the backward pass
    # stops at the head instead of running through the whole network)
    head = nnx.DiffState(0, nnx.All(nnx.Param, nnx.PathContains("to_pixels")))
    grads = nnx.jit(nnx.grad(lambda m, f: jnp.abs(m(f)[0] - f[:, 1:]).mean(), argnums=head))(model, frames)
    assert float(jnp.abs(grads.to_pixels.kernel[...]).max()) > 0


def test_the_changed_pixel_weight_adds_the_l1_of_the_pixels_that_change():
    prev = jnp.zeros((1, 1, 8, 8, 3))
    target = prev.at[:, :, :2, :2].set(1.0)  # 4 of 64 pixels change
    recon = prev  # the copy: wrong exactly on the changed pixels, by 1
    mask = jnp.ones((1, 1))
    plain, m0 = reconstruction_loss(recon, target, mask, jnp.int32(0), LossWeights(lpips=0.0, flow=0.0), None)
    weighted, m1 = reconstruction_loss(
        recon, target, mask, jnp.int32(0), LossWeights(lpips=0.0, flow=0.0, changed_pixels=2.0), None, previous=prev
    )
    np.testing.assert_allclose(float(plain), 4 / 64, rtol=1e-6)
    np.testing.assert_allclose(float(m1["changed_l1"]), 1.0, rtol=1e-6)
    np.testing.assert_allclose(float(weighted), 4 / 64 + 2.0, rtol=1e-6)


def test_time_padding_zeros_keeps_the_official_parameters():
    """The default layout's variables are the official ones, path for path (checkpoints and artifacts unchanged)."""
    paths = {"/".join(map(str, p)) for p, _ in nnx.to_flat_state(nnx.state(LatentActionModel(SHAPE, rngs=nnx.Rngs(0))))}
    assert "encoder/blocks/0/peg/conv/kernel" in paths and "vq_down/0/kernel" in paths
    free = LatentActionModel(dataclasses.replace(SHAPE, time_padding="none"), rngs=nnx.Rngs(0))
    assert free.vq_down[0].kernel[...].shape[:3] == (1, 3, 3)
    assert free.encoder.blocks[0].peg.conv.kernel[...].shape[:3] == (1, 3, 3)


def test_an_unknown_time_padding_is_refused_with_its_key():
    with pytest.raises(ValueError, match="latent.model.time_padding"):
        LAMShape(time_padding="reflect")


def test_berhu_is_l1_below_its_knee_and_squared_above_it():
    """berHu keeps L1's pull to the exact copy on small errors (constant gradient) and MSE's pull to the mean on
    large ones; it meets L1 at the knee."""
    c, mask, step = 0.05, jnp.ones((1, 1)), jnp.int32(0)
    w = LossWeights(lpips=0.0, flow=0.0, pixel_loss="berhu", berhu_threshold=c)
    target = jnp.zeros((1, 1, 4, 4, 3))

    def pixel(e):
        return float(reconstruction_loss(target + e, target, mask, step, w, None)[1]["pixel"])

    np.testing.assert_allclose(pixel(0.02), 0.02, rtol=1e-6)  # L1 below the knee
    np.testing.assert_allclose(pixel(0.5), (0.25 + c * c) / (2 * c), rtol=1e-6)  # squared above
    np.testing.assert_allclose(pixel(c), c, rtol=1e-6)  # both branches meet at the knee
    grad = lambda loss_w, e: float(  # noqa: E731
        jax.grad(lambda x: reconstruction_loss(target + x, target, mask, step, loss_w, None)[0])(jnp.float32(e))
    )
    mse = LossWeights(lpips=0.0, flow=0.0, pixel_loss="mse")
    # a faint correction on a static pixel: berHu pushes it back as hard as L1 does, MSE barely at all
    np.testing.assert_allclose(grad(w, 0.004), 1.0, rtol=1e-5)
    np.testing.assert_allclose(grad(mse, 0.004), 0.008, rtol=1e-4)
    np.testing.assert_allclose(grad(w, 0.5), 0.5 / c, rtol=1e-5)  # a large error: the mean's pull, scaled


def test_the_decoder_l1_splits_into_static_and_changed_pixels():
    """`decoder_l1s`: at init the residual decoder is the copy (no error on the pixels that stay, the copy's on those
    that change); a decoder that renders whole frames errs on the static pixels too, and the parts add up."""
    from vipra_jax.models.lam_stats import decoder_l1s

    rng = np.random.default_rng(0)
    clips = np.repeat(rng.integers(0, 256, (4, 1, 32, 32, 3), dtype=np.uint8), 4, axis=1)
    for t in range(4):  # a bright 6 px square moving 4 px a step to the right
        clips[:, t, 10:16, 2 + 4 * t : 8 + 4 * t] = 250
    residual = LatentActionModel(
        dataclasses.replace(SHAPE, residual_decoder=True, decoder_context="previous"), rngs=nnx.Rngs(0)
    )
    r = decoder_l1s(residual, clips)
    assert r["static_l1"] == 0.0 and r["l1"] > 0
    np.testing.assert_allclose(r["l1"], r["copy_l1"], rtol=1e-6)
    np.testing.assert_allclose(r["changed_l1"], r["copy_changed_l1"], rtol=1e-5)
    np.testing.assert_allclose(r["changed_fraction"], 2 * 6 * 4 / (32 * 32), rtol=1e-6)
    full = decoder_l1s(LatentActionModel(SHAPE, rngs=nnx.Rngs(0)), clips)
    assert full["static_l1"] > 0.1 * full["l1"]
    np.testing.assert_allclose(full["static_l1"] + full["changed_l1"], full["l1"], rtol=1e-6)


def test_a_berhu_knee_of_zero_is_refused_with_its_key():
    from vipra_jax import config as C

    with pytest.raises(C.ConfigError, match="latent.berhu_threshold"):
        C.override(C.preset("tiny"), {"latent.berhu_threshold": 0.0})
