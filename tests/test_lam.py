import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
from flax import nnx
from lam_helpers import SHAPE, batch_fn, moving_squares, setup

from vipra_jax.models.lam import LatentActionModel, LossWeights, flow_weight
from vipra_jax.train.loop import fit


def _model(seed=0):
    return LatentActionModel(SHAPE, rngs=nnx.Rngs(seed))


def test_lam_shapes_and_hard_codes():
    m = _model()
    # clips of the other tests' shape (2 x 6 frames): the eager ops they run are compiled once for all three
    clips = jnp.asarray(moving_squares(2, frames=6)) / 255.0
    recon, idx, z = m(clips, jax.random.PRNGKey(0))
    assert recon.shape == (2, 5, 32, 32, 3) and idx.shape == (2, 5, 4) and z.shape == (2, 5, 4, 32)
    assert int(idx.max()) < SHAPE.codebook_size
    hard = m.infer_codes(clips)
    np.testing.assert_array_equal(hard, idx)  # the noise changes the output, never the chosen codes
    np.testing.assert_array_equal(m.infer_codes(clips), hard)


def test_decoder_is_causal_in_time_and_encoder_is_not():
    m = _model()
    clips = jnp.asarray(moving_squares(2, frames=6, seed=1)) / 255.0
    codes = m.codes_to_vectors(m.infer_codes(clips))
    base = m.decode(clips[:, :-1], codes)
    k = 2  # prediction of frame k+1 uses context frames <= k and codes of transitions <= k
    later = clips.at[:, k + 1 :].set(jax.random.uniform(jax.random.PRNGKey(5), clips[:, k + 1 :].shape))
    other_codes = codes.at[:, k + 1 :].set(m.codebook[...][0])
    changed = m.decode(later[:, :-1], other_codes)
    np.testing.assert_allclose(changed[:, : k + 1], base[:, : k + 1], atol=1e-5)
    assert float(jnp.abs(changed[:, k + 1 :] - base[:, k + 1 :]).max()) > 1e-3
    # the inverse-dynamics encoder sees the whole clip: a later frame changes the first transition's latent
    z0, z1 = m.encode(clips), m.encode(later)
    assert float(jnp.abs(z0[:, 0] - z1[:, 0]).max()) > 1e-4


def test_a_previous_frame_decoder_reads_no_earlier_frame_and_no_other_transitions_codes():
    """decoder_context "previous": frame t+1 comes from frame t and transition t's codes alone, while the clip
    decoder carries earlier frames forward."""
    clips = jnp.asarray(moving_squares(2, frames=6, seed=2)) / 255.0
    noise = jax.random.uniform(jax.random.PRNGKey(3), clips[:, :2].shape)
    for context, reads_history in (("previous", False), ("clip", True)):
        m = LatentActionModel(dataclasses.replace(SHAPE, decoder_context=context), rngs=nnx.Rngs(0))
        codes = m.codes_to_vectors(m.infer_codes(clips))
        base = m.decode(clips[:, :-1], codes)
        # frames 0 and 1 and transitions 0 and 1's codes replaced: predictions of frames 3.. (from frames 2..) only
        # change if the decoder looks further back than the previous frame
        changed = m.decode(clips[:, :-1].at[:, :2].set(noise), codes.at[:, :2].set(m.codebook[...][1]))
        later = float(jnp.abs(changed[:, 2:] - base[:, 2:]).max())
        assert (later > 1e-3) if reads_history else (later < 1e-5), (context, later)
        assert float(jnp.abs(changed[:, :2] - base[:, :2]).max()) > 1e-3  # the replaced ones do change


def test_flow_weight_is_zero_then_ramps_linearly():
    w = LossWeights(flow=0.1, flow_kickin_step=100, flow_warmup_steps=10)
    got = [float(flow_weight(jnp.int32(s), w)) for s in (0, 99, 100, 105, 110, 500)]
    np.testing.assert_allclose(got, [0, 0, 0, 0.05, 0.1, 0.1], atol=1e-7)


def test_lam_loss_falls_and_codes_are_replaced_inside_the_jitted_step():
    data = moving_squares(64, frames=4, seed=2)
    _, state, step = setup(max_update_step=1200)  # replacements every step up to 10, every 10 up to 100
    # starve codes 1..7: an all-equal codebook sends every latent to code 0
    state.params["codebook"].set_value(jnp.zeros_like(state.params["codebook"][...]).at[0].set(1.0))
    step = jax.jit(step)
    s1, m1 = step(state, batch_fn(data, 8)(0))
    assert float(m1["replaced_codes"]) == 7  # step 1 is due: 7 of 8 codes were unused
    np.testing.assert_array_equal(s1.buffers["usage"][...], 0)  # counts reset after a replacement
    cb = np.asarray(s1.params["codebook"][...])
    groups = []  # rows equal to within 1e-6: copies of the used code (plus 1e-8 noise)
    for r in cb:
        if not any(np.abs(r - g).max() < 1e-6 for g in groups):
            groups.append(r)
    assert len(groups) <= 2
    final, last = fit(s1, step, batch_fn(data, 8), 60, log_every=10)
    # off schedule (step 11..19), usage accumulates: 8 clips x 3 transitions x 4 codes per step
    s_off, _ = step(final.replace(step=jnp.int32(14)), batch_fn(data, 8)(99))
    assert int(s_off.buffers["usage"][...].sum()) == int(final.buffers["usage"][...].sum()) + 8 * 3 * 4
    assert float(last["loss"]) < 0.6 * float(m1["loss"])
    assert float(last["unique_codes"]) >= 2  # replacement revived the codebook


def test_latent_restarts_revive_a_collapsed_codebook_where_copies_do_not():
    data = moving_squares(64, frames=4, seed=2)
    revived = {}
    for restart in ("copy", "latent"):
        _, state, step = setup(max_update_step=1200, restart=restart)
        # a collapsed codebook: every code equal, so every latent goes to code 0
        state.params["codebook"].set_value(jnp.ones_like(state.params["codebook"][...]))
        step = jax.jit(step)
        s1, m1 = step(state, batch_fn(data, 8)(0))  # step 1 is due: 7 of 8 codes are replaced
        assert float(m1["replaced_codes"]) == 7
        pool = np.asarray(s1.buffers["restart_pool"][...])
        assert pool.shape == (4 * SHAPE.codebook_size, SHAPE.quant_dim) and np.abs(pool).sum() > 0
        _, m2 = step(s1, batch_fn(data, 8)(1))
        revived[restart] = float(m2["unique_codes"])
    assert revived["copy"] <= 2  # float32 duplicates: argmin (near-)ties keep the latents on one code
    assert revived["latent"] >= 4  # restarted where the latents are, they are chosen at once
