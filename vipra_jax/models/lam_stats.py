"""Held-out measures of a trained latent action model, shared by the `latent` stage's gates and the controlled
benchmark (evals/lam_controlled.py): code statistics (usage, perplexity, perplexity given the transition's place,
agreement with the same clip held still) and the decoder's L1 with the true codes, with the codes shuffled across
transitions, and of copying the previous frame (docs/latent_actions.md).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from vipra_jax.models.lam import CHANGE_THRESHOLD, LatentActionModel


def code_statistics(model: LatentActionModel, clips: np.ndarray) -> dict:
    """Hard-code usage over fixed clips: perplexity, unique codes, entropy (bits), counts per token position; and
    whether the codes see motion at all: the perplexity given the transition's index in the clip and the token
    position (1.0: the codes are fixed by where a transition sits, whatever moves), and the share of codes equal to
    those of the same clip held still (its first frame repeated; 1.0: the codes ignore the motion)."""
    infer = jax.jit(lambda m, x: m.infer_codes(x.astype(jnp.float32) / 255))
    idx = np.asarray(infer(model, jnp.asarray(clips)))  # [B, T-1, C]
    still = np.asarray(infer(model, jnp.asarray(np.repeat(clips[:, :1], clips.shape[1], axis=1))))
    k = model.shape.codebook_size
    counts = np.bincount(idx.reshape(-1), minlength=k)
    p = counts / counts.sum()
    entropy = float(-(p[p > 0] * np.log2(p[p > 0])).sum())
    per_position = np.stack([np.bincount(idx[..., c].reshape(-1), minlength=k) for c in range(idx.shape[-1])])
    per_slot = np.stack(
        [np.bincount(idx[:, j, c], minlength=k) for j in range(idx.shape[1]) for c in range(idx.shape[2])]
    )
    return {
        "perplexity": float(2**entropy),
        "unique_codes": int((counts > 0).sum()),
        "entropy_bits": entropy,
        "counts": counts.tolist(),
        "counts_per_position": per_position.tolist(),
        "perplexity_per_position": [round(float(x), 4) for x in _perplexities(per_position)],
        # exp of the mean entropy over (transition index, token position): the code's spread where it sits
        "perplexity_given_transition": round(float(np.exp(np.mean(np.log(_perplexities(per_slot))))), 4),
        "static_agreement": round(float((idx == still).mean()), 4),
        "clips": len(clips),
    }


def _perplexities(counts: np.ndarray) -> np.ndarray:
    """exp(entropy) of each row of code counts."""
    p = counts / np.maximum(counts.sum(1, keepdims=True), 1)
    return np.exp(-np.sum(np.where(p > 0, p * np.log(np.where(p > 0, p, 1.0)), 0.0), axis=1))


def decoder_l1s(model: LatentActionModel, clips: np.ndarray, seed: int = 0) -> dict:
    """Mean L1 (pixels in [0, 1]) of frames 1..T-1 of uint8 `clips` [B, T, H, W, 3] decoded with their own hard codes
    (`l1`), with the hard codes of other transitions (`shuffled_l1`: a fixed random permutation over all the
    clips' transitions, `seed`), and of copying frame t for frame t+1 (`copy_l1`); with the two ratios the gate reads
    (`l1_over_copy`, `shuffled_l1_ratio`: 1.0 means the decoder ignores the codes). Where the decoder loses to the
    copy: `static_l1` is its L1 summed over the pixels that do not change (the copy's error there is zero, so all of
    it is excess) divided by all pixels, `changed_l1` the same over the pixels that change (compare
    `copy_changed_l1`); `static_l1 + changed_l1 == l1`, `changed_fraction` is the share of pixels that change."""
    frames = jnp.asarray(clips, jnp.float32) / 255
    b, t = frames.shape[:2]
    ids = np.asarray(_infer(model, frames))  # [B, T-1, C]
    flat = ids.reshape(b * (t - 1), -1)
    shuffled = flat[np.random.default_rng([seed, 11]).permutation(len(flat))].reshape(ids.shape)
    target = frames[:, 1:]
    l1, static_l1 = (float(x) for x in _decode_l1(model, frames, jnp.asarray(ids)))
    shuffled_l1 = float(_decode_l1(model, frames, jnp.asarray(shuffled))[0])
    copy_err = jnp.abs(target - frames[:, :-1])
    copy_l1 = float(copy_err.mean())
    return {
        "l1": l1,
        "shuffled_l1": shuffled_l1,
        "copy_l1": copy_l1,
        "l1_over_copy": l1 / max(copy_l1, 1e-12),
        "shuffled_l1_ratio": shuffled_l1 / max(l1, 1e-12),
        "static_l1": static_l1,
        "changed_l1": l1 - static_l1,
        "copy_changed_l1": float((copy_err * _changed(frames)).mean()),
        "changed_fraction": float(_changed(frames).mean()),
    }


def _changed(frames: jax.Array) -> jax.Array:
    """[B, T-1, H, W, 1]: 1 where a pixel changes from frame t to t+1 (the loss's own threshold)."""
    return (jnp.abs(frames[:, 1:] - frames[:, :-1]).max(-1, keepdims=True) > CHANGE_THRESHOLD).astype(frames.dtype)


@jax.jit
def _infer(model: LatentActionModel, frames: jax.Array) -> jax.Array:
    return model.infer_codes(frames)


@jax.jit
def _decode_l1(model: LatentActionModel, frames: jax.Array, ids: jax.Array) -> tuple[jax.Array, jax.Array]:
    """(mean L1 of the decoded frames, the part of that mean from the pixels that do not change)."""
    err = jnp.abs(model.decode(frames[:, :-1], model.codes_to_vectors(ids)) - frames[:, 1:])
    return err.mean(), (err * (1 - _changed(frames))).mean()
