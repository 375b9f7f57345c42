"""The LAM's quality gates on held-out clips: collapse by perplexity, unused codes, codes blind to motion, and a
decoder that does not beat the copy or does not need its codes."""

from dataclasses import dataclass

import jax.numpy as jnp
import numpy as np
from flax import nnx

from stages.latent import code_statistics, collapse_findings, decoder_findings
from vipra_jax.models.lam import LAMShape, LatentActionModel
from vipra_jax.models.lam_stats import decoder_l1s


@dataclass(frozen=True)
class _Shape:
    codebook_size: int = 8


class PlaceCoder(nnx.Module):
    """Codes fixed by where a transition sits in the clip (what the `cpu` LAM learned): motion never matters."""

    def __init__(self):
        self.shape = _Shape()

    def infer_codes(self, frames):
        b, t = frames.shape[:2]
        return jnp.broadcast_to(jnp.arange(t - 1)[None, :, None] % 8, (b, t - 1, 4)).astype(jnp.int32)


class MotionCoder(nnx.Module):
    """Codes from the mean absolute frame difference of each transition, per image quadrant."""

    def __init__(self):
        self.shape = _Shape()

    def infer_codes(self, frames):
        d = jnp.abs(frames[:, 1:] - frames[:, :-1])  # [B, T-1, H, W, 3]
        h, w = d.shape[2] // 2, d.shape[3] // 2
        quads = [d[:, :, :h, :w], d[:, :, :h, w:], d[:, :, h:, :w], d[:, :, h:, w:]]
        return jnp.stack([jnp.clip((q.mean((2, 3, 4)) * 16).astype(jnp.int32), 0, 7) for q in quads], axis=-1)


def _clips(n=48, t=6, size=8, seed=0):
    """Clips whose frames move by a random amount each step (uint8, [n, t, size, size, 3])."""
    rng = np.random.default_rng(seed)
    base = rng.integers(0, 256, (n, 1, size, size, 3))
    steps = rng.integers(0, 256, (n, t, size, size, 3)) * rng.uniform(0, 1, (n, t, 1, 1, 1))
    return np.clip(base + np.cumsum(steps, 1) % 256 - 128, 0, 255).astype(np.uint8)


def test_codes_fixed_by_the_place_in_the_clip_pass_perplexity_but_fail_the_motion_gate():
    stats = code_statistics(PlaceCoder(), _clips())
    # five transition indices, five codes used evenly: the marginal perplexity looks healthy
    assert stats["perplexity"] > 4.9 and stats["unique_codes"] == 5
    assert stats["perplexity_given_transition"] == 1.0 and stats["static_agreement"] == 1.0
    findings = collapse_findings(stats, min_perplexity=4.0, max_static_agreement=0.8)
    assert any("do not see the motion" in f for f in findings)
    assert not any("perplexity 5" in f and "below" in f for f in findings)


def test_codes_that_follow_the_motion_pass_the_motion_gate():
    stats = code_statistics(MotionCoder(), _clips())
    assert stats["static_agreement"] < 0.3  # a clip held still gives code 0 everywhere; moving clips rarely do
    assert stats["perplexity_given_transition"] > 2.0
    assert not any("motion" in f for f in collapse_findings(stats, min_perplexity=1.0, max_static_agreement=0.8))


def test_the_gate_names_each_finding():
    stats = {"counts": [10, 0, 0, 0], "perplexity": 1.0, "unique_codes": 1}
    findings = collapse_findings(stats, min_perplexity=2.0)
    assert findings == ["perplexity 1.00 of 4 codes is below latent.min_perplexity 2.0", "3 of 4 codes are never used"]
    # statistics written before the motion measure (no static_agreement) are judged as before
    assert collapse_findings({**stats, "perplexity": 3.0, "unique_codes": 4}, 2.0, 0.5) == []


class OracleDecoder(nnx.Module):
    """Codes that name the transition, and a decoder that looks its next frame up: it needs the codes entirely."""

    def __init__(self, clips):
        self.shape = _Shape(codebook_size=clips.shape[0] * (clips.shape[1] - 1))
        self.next_frames = nnx.Variable(jnp.asarray(clips[:, 1:], jnp.float32).reshape(-1, *clips.shape[2:]) / 255)

    def infer_codes(self, frames):
        b, t = frames.shape[:2]
        return jnp.arange(b * (t - 1)).reshape(b, t - 1, 1)

    def codes_to_vectors(self, idx):
        return idx[..., None]

    def decode(self, context, codes):
        return self.next_frames[...][codes[..., 0, 0]]


def test_the_decoder_gate_passes_a_decoder_that_needs_its_codes():
    clips = _clips(n=8, t=4, size=8)
    l1s = decoder_l1s(OracleDecoder(clips), clips, seed=0)
    assert l1s["l1"] == 0.0 and l1s["copy_l1"] > 0.05
    assert l1s["shuffled_l1"] > 0.05 and l1s["shuffled_l1_ratio"] > 1e6
    assert decoder_findings(l1s, max_l1_over_copy=1.0, min_shuffled_l1_ratio=1.1) == []


def test_the_decoder_gate_fails_a_decoder_that_copies_the_previous_frame():
    """A residual decoder at init outputs frame t whatever the codes: L1 equals copy-L1, shuffling changes nothing."""
    shape = LAMShape(image_size=32, patch_size=8, dim=32, heads=2, dim_head=16, residual_decoder=True)
    clips = np.random.default_rng(0).integers(0, 256, (4, 4, 32, 32, 3), np.uint8)
    l1s = decoder_l1s(LatentActionModel(shape, rngs=nnx.Rngs(0)), clips, seed=0)
    np.testing.assert_allclose(l1s["l1"], l1s["copy_l1"], rtol=1e-6)
    np.testing.assert_allclose(l1s["shuffled_l1_ratio"], 1.0, rtol=1e-6)
    findings = decoder_findings(l1s, max_l1_over_copy=1.0, min_shuffled_l1_ratio=1.1)
    assert len(findings) == 2 and "copy-L1" in findings[0] and "does not need the codes" in findings[1]
    assert decoder_findings(l1s, max_l1_over_copy=1.01, min_shuffled_l1_ratio=1.0) == []
