"""The image tokenizer: FSQ's code maps, pixel shuffle, latents that stay unsaturated, and reconstruction that improves
with training."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from flax import nnx

from tests.lam_helpers import moving_squares
from vipra_jax.models import nsvq
from vipra_jax.models.vq_tokenizer import (
    FSQ,
    TokenizerShape,
    VQTokenizer,
    depth_to_space,
    psnr,
    space_to_depth,
)
from vipra_jax.train.optim import OptimConfig, build_optimizer
from vipra_jax.train.state import init_state, make_train_step


@pytest.mark.parametrize("levels", [(4, 4, 4), (8, 5, 5, 5), (3, 2)])
def test_fsq_indices_and_codes_are_inverse_and_cover_the_codebook(levels):
    fsq = FSQ(levels)
    n = int(np.prod(levels))
    idx = jnp.arange(n)
    codes = fsq.indices_to_codes(idx)
    assert float(jnp.abs(codes).max()) <= 1.0
    np.testing.assert_array_equal(np.asarray(fsq.codes_to_indices(codes)), np.arange(n))
    z = jax.random.uniform(jax.random.key(0), (100_000, len(levels)), minval=-3, maxval=3)
    q = fsq.quantize(z)
    used = np.unique(np.asarray(fsq.codes_to_indices(q)))
    assert used.min() >= 0 and used.max() < n and len(used) == n  # wide inputs reach every code
    np.testing.assert_allclose(np.asarray(fsq.indices_to_codes(fsq.codes_to_indices(q))), np.asarray(q), atol=1e-6)


def test_fsq_passes_gradients_straight_through_the_rounding():
    fsq = FSQ((5, 5))
    z = jnp.array([[0.3, -0.2]])
    g = jax.grad(lambda z: jnp.sum(fsq.quantize(z)))(z)
    g_bound = jax.grad(lambda z: jnp.sum(fsq.bound(z) / fsq.half_width))(z)
    np.testing.assert_allclose(np.asarray(g), np.asarray(g_bound), rtol=1e-6)
    assert float(jnp.abs(g).min()) > 0


def test_depth_to_space_places_channels_as_2x2_pixels():
    x = jnp.arange(2 * 3 * 3 * 8, dtype=jnp.float32).reshape(2, 3, 3, 8)
    y = np.asarray(depth_to_space(x, 2))
    assert y.shape == (2, 6, 6, 2)
    xn = np.asarray(x)
    for i, j, a, b, c in np.ndindex(
        3, 3, 2, 2, 2
    ):  # pixel (2i + a, 2j + b), channel c <- input channel (2a + b) * 2 + c
        assert y[1, 2 * i + a, 2 * j + b, c] == xn[1, i, j, (2 * a + b) * 2 + c]


def test_space_to_depth_inverts_depth_to_space():
    x = jax.random.normal(jax.random.key(0), (2, 8, 8, 3))
    y = space_to_depth(x, 2)
    assert y.shape == (2, 4, 4, 12)
    np.testing.assert_array_equal(np.asarray(depth_to_space(y, 2)), np.asarray(x))
    np.testing.assert_array_equal(np.asarray(y[0, 1, 2, 3:6]), np.asarray(x[0, 2, 5]))  # pixel (2i, 2j + 1)


def test_shape_validation_names_the_field():
    with pytest.raises(ValueError, match="power of 2"):
        TokenizerShape(image_size=64, downsample=6)
    with pytest.raises(ValueError, match="not divisible"):
        TokenizerShape(image_size=40, downsample=16)
    with pytest.raises(ValueError, match="patch must be a power of 2 that divides downsample"):
        TokenizerShape(image_size=64, downsample=4, patch=8)
    with pytest.raises(ValueError, match="patch"):
        TokenizerShape(image_size=64, downsample=8, patch=3)
    s = TokenizerShape(image_size=64, downsample=8, levels=(8, 8, 8))
    assert (s.grid, s.tokens_per_frame, s.codebook_size) == (8, 64, 512)


def test_tokens_decode_and_reconstruction_improves_with_training():
    shape = TokenizerShape(image_size=32, channels=16, downsample=4, levels=(5, 5, 5))
    frames = moving_squares(48, frames=1, size=32, seed=0)[:, 0]
    train, held = frames[:40], jnp.asarray(frames[40:], jnp.float32) / 255
    model = VQTokenizer(shape, rngs=nnx.Rngs(0))
    tx = build_optimizer(OptimConfig(lr=3e-3), nnx.state(model, nnx.Param))

    def loss_fn(m, batch, step, key, frozen):
        x = batch.astype(jnp.float32) / 255
        recon, _ = m(x)
        loss = jnp.mean(jnp.abs(recon - x))
        return loss, {"loss": loss}

    graphdef, state = init_state(model, tx, 0)
    step = jax.jit(make_train_step(graphdef, tx, loss_fn))

    def held_psnr(state):
        m = nnx.merge(graphdef, state.params, state.buffers)
        return float(psnr(m.detokenize(m.tokenize(held)), held))

    before = held_psnr(state)
    for i in range(60):
        state, _ = step(state, jnp.asarray(train[(i * 8) % 40 : (i * 8) % 40 + 8]))
    after = held_psnr(state)
    assert after > before + 5.0, (before, after)
    m = nnx.merge(graphdef, state.params, state.buffers)
    tokens = m.tokenize(held)
    assert tokens.shape == (8, 8, 8) and tokens.dtype == jnp.int32
    assert int(tokens.min()) >= 0 and int(tokens.max()) < shape.codebook_size
    out = m.detokenize(tokens)
    assert out.shape == (8, 32, 32, 3) and float(out.min()) >= 0 and float(out.max()) <= 1


def _train(shape: TokenizerShape, frames: np.ndarray, steps: int, lr: float):
    """`steps` L1 steps at batch 16 (AdamW, clipped); returns (graphdef, state) after training."""
    model = VQTokenizer(shape, rngs=nnx.Rngs(0))
    tx = build_optimizer(OptimConfig(lr=lr), nnx.state(model, nnx.Param))

    def loss_fn(m, batch, step, key, frozen):
        x = batch.astype(jnp.float32) / 255
        recon, _ = m(x)
        loss = jnp.mean(jnp.abs(recon - x))
        return loss, {"loss": loss}

    graphdef, state = init_state(model, tx, 0)
    step = jax.jit(make_train_step(graphdef, tx, loss_fn))
    rng = np.random.default_rng(0)
    for _ in range(steps):
        state, _ = step(state, jnp.asarray(frames[rng.integers(0, len(frames), 16)]))
    return graphdef, state


@pytest.mark.parametrize("patch", [1, 2])
def test_latents_stay_in_tanh_range_and_use_many_codes(patch):
    # Without the GroupNorm before the latent projection the latents ran to |z| ~ 35 within 20 steps at the `cpu`
    # preset (FSQ 8x8x8), where tanh is flat: nearly every token took the same code (batch perplexity ~1.0).
    shape = TokenizerShape(image_size=32, channels=16, downsample=4, levels=(8, 8, 8), patch=patch)
    frames = moving_squares(64, frames=1, size=32, seed=1)[:, 0]
    graphdef, state = _train(shape, frames, 40, 3e-3)
    m = nnx.merge(graphdef, state.params, state.buffers)
    x = jnp.asarray(frames, jnp.float32) / 255
    z = m.encode(x)
    assert z.shape == (64, 8, 8, 3)
    assert float(jnp.mean(jnp.abs(z))) < 3.0  # tanh'(3) ~ 0.01: beyond it the straight-through gradient is gone
    ppl = float(nsvq.perplexity(nsvq.usage(m.tokenize(x), shape.codebook_size)))
    assert ppl > 8.0, ppl
