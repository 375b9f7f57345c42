"""The latent action model (LAQ, as the official ViPRA code builds it; docs/sources.md §1).

Encoder: a per-frame DINOv2-shaped ViT, then a bidirectional ST-transformer over the clip. The latent of transition
t -> t+1 is read at frame t+1 (`tokens[:, 1:]`), projected to `quant_dim` and downsampled by stride-(1, 2, 2) 3-D
convs from the patch grid to a `code_grid` x `code_grid` grid: `code_grid**2` codes per transition, each quantised by
NSVQ against a codebook of `codebook_size`. Decoder: patch embeddings of frames 0..T-2 plus one extra token per frame
made from that transition's codes, a causal ST-transformer with FiLM conditioning from the codes before every block,
and a linear head to pixels (unpatchified; no output activation, as official). It predicts frames 1..T-1.
Loss: L1 + lpips_weight * LPIPS + w(step) * flow consistency, w ramping from 0 at the kick-in step to flow_weight.
Options (defaults official; docs/latent_actions.md): `time_padding` of the PEG and code-grid convs along time,
`quantize_delta` (the change of the tokens from frame t to t+1, LAPA), `residual_decoder` (frame t + a zero-initialised
correction), and in the loss an MSE or berHu pixel term instead of L1 and an extra weight on the pixels that change.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import jax
import jax.numpy as jnp
from flax import nnx
from jaxtyping import Array, Float, Int

from vipra_jax.architecture import LatentModelConfig
from vipra_jax.fields import AtLeast1, check_fields
from vipra_jax.models import nsvq
from vipra_jax.models.layers import GEGLU
from vipra_jax.models.optical_flow import FlowConfig, flow_consistency_loss
from vipra_jax.models.st_transformer import STTransformer, time_conv
from vipra_jax.models.vit import ViT


class Usage(nnx.Variable):
    """Code usage counts since the last replacement (state, not a parameter)."""


class RestartPool(nnx.Variable):
    """Continuous latents of the latest training batch, where dead codes restart (state, not a parameter)."""


RESTART_POOL_PER_CODE = 4  # latents kept per code for data-dependent restarts


@dataclass(frozen=True)
class LAMShape(LatentModelConfig):
    """The `latent.model` part (`vipra_jax.architecture`, where each field is declared) plus the frame size."""

    image_size: AtLeast1 = 64  # data.image_size

    @property
    def grid(self) -> int:
        return self.image_size // self.patch_size

    @property
    def codes_per_transition(self) -> int:
        return self.code_grid**2

    def __post_init__(self):
        check_fields(self, "latent.model")  # the rules its fields carry, for a shape read from lam.json
        if self.image_size % self.patch_size:
            raise ValueError(
                f"latent.model.patch_size: data.image_size {self.image_size} is not a multiple of {self.patch_size}"
            )
        ratio = self.grid / self.code_grid
        if ratio < 1 or ratio != 2 ** round(math.log2(ratio)):
            raise ValueError(
                f"latent.model.code_grid: the patch grid ({self.grid}x{self.grid}) must be a power-of-two multiple of "
                f"code_grid, got {self.code_grid}"
            )


def _unpatchify(x: Float[Array, "B N PPC"], grid: int, patch: int) -> Float[Array, "B H W 3"]:
    b = x.shape[0]
    x = x.reshape(b, grid, grid, patch, patch, 3).transpose(0, 1, 3, 2, 4, 5)
    return x.reshape(b, grid * patch, grid * patch, 3)


class LatentActionModel(nnx.Module):
    def __init__(self, shape: LAMShape, *, rngs: nnx.Rngs):
        s = self.shape = shape
        self.encoder_vit = ViT(
            s.image_size, s.patch_size, s.dim, s.vit_depth, s.vit_heads, registers=s.vit_registers, rngs=rngs
        )
        self.encoder = STTransformer(
            s.enc_depth,
            s.dim,
            s.heads,
            s.dim_head,
            grid=s.grid,
            causal=False,
            peg=s.peg,
            time_padding=s.time_padding,
            attention=s.attention,
            rngs=rngs,
        )
        self.to_quant = nnx.Linear(s.dim, s.quant_dim, rngs=rngs)
        n_down = round(math.log2(s.grid // s.code_grid))
        self.vq_down = nnx.List(
            [time_conv(s.quant_dim, s.time_padding, False, stride=2, rngs=rngs) for _ in range(n_down)]
        )
        self.codebook = nnx.Param(jax.random.normal(rngs.params(), (s.codebook_size, s.quant_dim)))
        self.usage = Usage(jnp.zeros((s.codebook_size,), jnp.int32))
        self.restart_pool = RestartPool(jnp.zeros((RESTART_POOL_PER_CODE * s.codebook_size, s.quant_dim)))
        self.dec_patch = nnx.Conv(
            3, s.dim, (s.patch_size, s.patch_size), strides=(s.patch_size, s.patch_size), padding="VALID", rngs=rngs
        )
        self.dec_patch_norm = nnx.LayerNorm(s.dim, rngs=rngs)
        self.dec_pos = nnx.Param(nnx.initializers.truncated_normal(0.02)(rngs.params(), (1, 1, s.grid**2, s.dim)))
        self.code_to_cond = nnx.Linear(s.codes_per_transition * s.quant_dim, s.dim, rngs=rngs)
        self.cond_ff = GEGLU(s.dim, 4, rngs=rngs)
        self.decoder = STTransformer(
            s.dec_depth,
            s.dim,
            s.heads,
            s.dim_head,
            grid=s.grid,
            causal=True,
            cond_dim=s.dim,
            peg=s.peg,
            time_padding=s.time_padding,
            attention=s.attention,
            rngs=rngs,
        )
        self.to_pixels = nnx.Linear(s.dim, s.patch_size * s.patch_size * 3, rngs=rngs)
        if s.residual_decoder:  # the prediction starts at the copy of frame t: the loss is about the change
            self.to_pixels.kernel[...] = jnp.zeros_like(self.to_pixels.kernel[...])

    def frame_tokens(self, frames: Float[Array, "N H W 3"]) -> Float[Array, "N P D"]:
        """The per-frame ViT's patch tokens: they depend on the frame alone, so windows that share frames can share
        them (labelling runs the ViT once per frame, not once per window the frame is in)."""
        return self.encoder_vit(frames)

    def encode_tokens(self, tokens: Float[Array, "B T P D"]) -> Float[Array, "B T1 C Q"]:
        """Continuous latents of the T-1 transitions of clips given as `frame_tokens`."""
        b, t = tokens.shape[:2]
        s = self.shape
        tokens = self.encoder(tokens)
        # the latent of t -> t+1: frame t+1's tokens (official), or their change from frame t's (LAPA: a still
        # transition gives exactly zero, wherever it sits)
        tokens = tokens[:, 1:] - tokens[:, :-1] if s.quantize_delta else tokens[:, 1:]
        z = self.to_quant(tokens).reshape(b, t - 1, s.grid, s.grid, s.quant_dim)
        for i, conv in enumerate(self.vq_down):
            z = conv(z)
            if i < len(self.vq_down) - 1:
                z = jax.nn.leaky_relu(z)
        return z.reshape(b, t - 1, s.codes_per_transition, s.quant_dim)

    def encode(self, frames: Float[Array, "B T H W 3"]) -> Float[Array, "B T1 C Q"]:
        """Continuous latents (before quantisation) of the T-1 transitions of each clip."""
        b, t = frames.shape[:2]
        s = self.shape
        tokens = self.frame_tokens(frames.reshape(b * t, *frames.shape[2:])).reshape(b, t, s.grid**2, s.dim)
        return self.encode_tokens(tokens)

    def quantize(self, z: Float[Array, "B T1 C Q"], key: Array | None) -> tuple[Array, Int[Array, "B T1 C"]]:
        """NSVQ with `key` (training), hard codes without."""
        out, idx = nsvq.quantize(z.reshape(-1, z.shape[-1]), self.codebook[...], key)
        return out.reshape(z.shape), idx.reshape(z.shape[:-1])

    def codes_to_vectors(self, idx: Int[Array, "B T1 C"]) -> Float[Array, "B T1 C Q"]:
        return self.codebook[...][idx]

    def decode(self, context: Float[Array, "B T1 H W 3"], codes: Float[Array, "B T1 C Q"]) -> Array:
        """Frames 1..T-1 from frames 0..T-2 and the transitions' code vectors: causal in time over the clip, or
        (`decoder_context` "previous") each frame from its previous frame alone."""
        b, t1 = context.shape[:2]
        s = self.shape
        x = self.dec_patch(context.reshape(b * t1, *context.shape[2:]))
        x = self.dec_patch_norm(x.reshape(b, t1, s.grid**2, s.dim)) + self.dec_pos[...]
        cond = self.code_to_cond(codes.reshape(b, t1, -1))
        cond = cond + self.cond_ff(cond)
        x = jnp.concatenate([x, cond[:, :, None]], axis=2)  # the codes as one extra spatial token per frame
        if s.decoder_context == "previous":  # every transition its own one-frame clip: no history to extrapolate
            x = self.decoder(x.reshape(b * t1, 1, *x.shape[2:]), cond.reshape(b * t1, 1, -1))
            x = x.reshape(b, t1, *x.shape[2:])[:, :, : s.grid**2]
        else:
            x = self.decoder(x, cond)[:, :, : s.grid**2]
        pixels = self.to_pixels(x).reshape(b * t1, s.grid**2, -1)
        out = _unpatchify(pixels, s.grid, s.patch_size).reshape(b, t1, *context.shape[2:])
        return context + out if s.residual_decoder else out

    def __call__(self, frames: Float[Array, "B T H W 3"], key: Array | None = None):
        """(reconstruction of frames 1..T-1, code ids [B, T-1, C], continuous latents)."""
        z = self.encode(frames)
        zq, idx = self.quantize(z, key)
        return self.decode(frames[:, :-1], zq), idx, z

    def infer_codes(self, frames: Float[Array, "B T H W 3"]) -> Int[Array, "B T1 C"]:
        """Hard code ids of every transition of each clip (labelling)."""
        return self.quantize(self.encode(frames), None)[1]

    def infer_window_codes(self, frames: Float[Array, "N H W 3"], idx: Int[Array, "B T"]) -> Int[Array, "B T1 C"]:
        """`infer_codes` of the clips `frames[idx]`, with the ViT run once per frame of the span."""
        tokens = self.frame_tokens(frames)
        return self.quantize(self.encode_tokens(tokens[idx]), None)[1]


@dataclass(frozen=True)
class LossWeights:
    lpips: float = 0.5
    flow: float = 0.1
    flow_kickin_step: int = 60_000
    flow_warmup_steps: int = 10_000
    changed_pixels: float = 0.0  # extra L1 weight on the pixels that change from frame t to t+1
    pixel_loss: str = "l1"  # "l1" (official), "mse" or "berhu": the pixel term of the loss (L1 is logged either way)
    berhu_threshold: float = 0.05  # berHu: L1 for errors up to this, squared above (scaled to meet L1 there)


CHANGE_THRESHOLD = 2 / 255  # a pixel "changes" when a channel moves by more than this (8-bit rounding aside)


def flow_weight(step: Int[Array, ""], w: LossWeights) -> Float[Array, ""]:
    """0 before the kick-in step, then a linear ramp to `w.flow` over the warm-up steps (official)."""
    ramp = jnp.clip((step - w.flow_kickin_step) / max(w.flow_warmup_steps, 1), 0.0, 1.0)
    return jnp.where(step < w.flow_kickin_step, 0.0, w.flow * ramp)


def reconstruction_loss(
    recon: Float[Array, "B T1 H W 3"],
    target: Float[Array, "B T1 H W 3"],
    mask: Float[Array, "B T1"],
    step: Int[Array, ""],
    weights: LossWeights,
    lpips_fn,
    flow_cfg: FlowConfig = FlowConfig(),
    previous: Float[Array, "B T1 H W 3"] | None = None,
) -> tuple[Float[Array, ""], dict[str, Array]]:
    """L1 + w_lpips * LPIPS(2x - 1) + w(step) * flow over the valid predicted frames (`mask`); with
    `weights.changed_pixels` (needs `previous`, the frames before the targets) plus that weight times the L1 over the
    pixels that change, so a small moving object is not drowned by the static scene."""
    b, t1 = recon.shape[:2]
    denom = jnp.maximum(mask.sum(), 1.0)
    err = jnp.abs(recon - target)
    l1 = jnp.sum(err.mean((2, 3, 4)) * mask) / denom
    # L1's best guess for a pixel is its conditional median: the copy of frame t until the codes make a change more
    # likely than not, so a decoder that starts at the copy gets no pull towards codes that are barely informative;
    # the squared error's best guess is the mean, which moves with any information the codes carry.
    # berHu (reverse Huber) is L1 near zero and squared beyond `c`: exact copies of the static pixels are its
    # optimum as with L1 (the squared error tolerates a faint correction everywhere, and every bit of it is L1 lost
    # to the copy), while a large error is pulled to the mean as with MSE.
    if weights.pixel_loss == "mse":
        pixel = jnp.sum((err * err).mean((2, 3, 4)) * mask) / denom
    elif weights.pixel_loss == "berhu":
        c = weights.berhu_threshold
        per = jnp.where(err <= c, err, (err * err + c * c) / (2 * c))
        pixel = jnp.sum(per.mean((2, 3, 4)) * mask) / denom
    else:
        pixel = l1
    changed_l1 = jnp.float32(0.0)
    if weights.changed_pixels:
        changed = (jnp.abs(target - previous).max(-1, keepdims=True) > CHANGE_THRESHOLD).astype(err.dtype)
        per_frame = (err * changed).sum((2, 3, 4)) / jnp.maximum(3 * changed.sum((2, 3, 4)), 1.0)
        changed_l1 = jnp.sum(per_frame * mask) / denom
    flat = lambda x: x.reshape(b * t1, *x.shape[2:]) * 2 - 1  # noqa: E731
    lp = jnp.sum(lpips_fn(flat(recon), flat(target)).reshape(b, t1) * mask) / denom if weights.lpips else 0.0
    w_flow = flow_weight(step, weights)
    flow = jnp.float32(0.0)
    if weights.flow > 0 and t1 >= 2:  # the flow estimate costs most of a step: skipped while its weight is zero
        flow = jax.lax.cond(
            w_flow > 0, lambda: flow_consistency_loss(recon, target, mask, flow_cfg), lambda: jnp.float32(0.0)
        )
    loss = pixel + weights.changed_pixels * changed_l1 + weights.lpips * lp + w_flow * flow
    metrics = {"loss": loss, "l1": l1, "pixel": pixel, "lpips": jnp.asarray(lp), "flow": flow, "flow_weight": w_flow}
    if weights.changed_pixels:
        metrics["changed_l1"] = changed_l1
    return loss, metrics
