"""The calibrating baseline: a Diffusion-Policy-style visuomotor policy over raw pixels (docs/baseline.md; the
recipe: docs/sources.md §8).

Frames t-1 and t (uint8 pixels, no tokenizer) each go through one GroupNorm ResNet (models/pixel_encoder.py, the
encoder the token policies' `finetune.model.pixel_encoder resnet` shares), pooled into spatial-softmax
keypoints (Diffusion Policy's pooling) and the mean of the last feature map; the instruction's text rows (MiniLM
features or BPE ids, as the ViPRA policies get them) are mean-pooled over their valid positions; with
`proprio_dim` > 0 the proprio vector joins, z-scored by the training demos' statistics (buffers of the model). An
MLP makes the observation feature that conditions, with the flow time, every FiLM residual block of a 1D-conv
denoiser over the whole action chunk.

The flow matching is ViPRA-FM's (models/fm_head.py), so the comparison is of the path from pixels to actions
only: t ~ (1 - sigma)(1 - Beta(a, b)), x_t = (1 - (1 - sigma) t) eps + t a, target a - (1 - sigma) eps, the mean
squared velocity error over the chunk, and the same Euler integrator from noise at t = 0 to the chunk at t = 1,
over actions normalised by `ActionStats`.
"""

from __future__ import annotations

import dataclasses
import json
from dataclasses import dataclass

import jax
import jax.numpy as jnp
from flax import nnx
from jaxtyping import Array, Float

from vipra_jax.architecture import VisuomotorModelConfig
from vipra_jax.fields import check_fields
from vipra_jax.models import sampling
from vipra_jax.models.batch import Actions, Observation, Text
from vipra_jax.models.fm_head import FlowMatching, sample_time, standard_normal, time_embedding
from vipra_jax.models.pixel_encoder import ImageEncoder, PixelEncoderShape, to_unit
from vipra_jax.models.text import MINILM_WIDTH
from vipra_jax.models.video_action_head import ActionShape

PROPRIO_DIM = 8  # TCP xyz, quaternion wxyz, gripper opening (envs/bridge_env.py, the demos' /proprio)


class ShapeError(ValueError):
    """A visuomotor shape that cannot be built; the message names the `finetune.visuomotor` field."""


@dataclass(frozen=True, kw_only=True)
class VisuomotorShape(VisuomotorModelConfig):
    """Everything the architecture is built from (`visuomotor.json` of a `finetune_visuomotor` artifact): the
    architecture part of `finetune.visuomotor` (`vipra_jax.architecture`, where each field is declared) plus what
    comes from elsewhere."""

    image_size: int  # square frames the policy was trained on (data.image_size; the loop must render these)
    horizon: int  # actions per chunk (`finetune.model.action_chunk`)
    action_dim: int  # data.action_dim
    text_vocab: int = 0  # BPE vocabulary size of the demos' tokenizer (0 with MiniLM)
    proprio_dim: int = 0  # 0: the proprio vector is not read (finetune.visuomotor.proprio false)

    def __post_init__(self) -> None:
        check_fields(self, "finetune.visuomotor")  # the rules its fields carry, for a shape read from visuomotor.json
        bad = [w for w in (*self.widths, self.denoiser_width) if w % self.groups]
        if not self.widths:
            raise ShapeError("finetune.visuomotor.widths: expected at least one stage width")
        if bad:
            raise ShapeError(
                f"finetune.visuomotor.groups: {self.groups} does not divide width {bad[0]} "
                "(every entry of widths and denoiser_width must be a multiple of it)"
            )
        if self.text_encoder == "bpe" and self.text_vocab < 1:
            raise ShapeError("visuomotor shape: text_encoder bpe needs text_vocab >= 1")

    def to_json(self) -> bytes:
        return json.dumps(dataclasses.asdict(self), indent=1, sort_keys=True).encode()

    @classmethod
    def from_json(cls, text: str) -> VisuomotorShape:
        d = json.loads(text)
        return cls(**{**d, "widths": tuple(d["widths"])})

    @property
    def encoder(self) -> PixelEncoderShape:
        """The ResNet's part of the shape (models/pixel_encoder.py, shared with the token policies' pixel tokens)."""
        return PixelEncoderShape(self.widths, self.blocks, self.groups, self.stem_stride, self.keypoints)

    @property
    def action(self) -> ActionShape:
        """The chunk as the loop and the reports read it: an FM chunk whose actions all see each other, no dropout."""
        return ActionShape(
            head="fm",
            action_chunk=self.horizon,
            action_dim=self.action_dim,
            action_attention="bidirectional",
            dropout=0.0,
        )


class ProprioStats(nnx.Variable):
    """The training demos' proprio mean and std: saved with the weights, never optimised."""


class FiLMBlock(nnx.Module):
    """Two 1D convs over the chunk's time axis with GroupNorm and Mish, the second scaled and shifted by the
    conditioning (Diffusion Policy's ConditionalResidualBlock1D), plus the residual."""

    def __init__(self, width: int, cond: int, kernel: int, groups: int, *, rngs: nnx.Rngs):
        self.conv1 = nnx.Conv(width, width, (kernel,), rngs=rngs)
        self.norm1 = nnx.GroupNorm(width, num_groups=groups, rngs=rngs)
        self.conv2 = nnx.Conv(width, width, (kernel,), rngs=rngs)
        self.norm2 = nnx.GroupNorm(width, num_groups=groups, rngs=rngs)
        self.film = nnx.Linear(cond, 2 * width, rngs=rngs)

    def __call__(self, x: Float[Array, "B H D"], cond: Float[Array, "B C"]) -> Float[Array, "B H D"]:
        h = jax.nn.mish(self.norm1(self.conv1(x)))
        scale, shift = jnp.split(self.film(cond)[:, None], 2, axis=-1)
        h = h * (1 + scale) + shift
        h = jax.nn.mish(self.norm2(self.conv2(h)))
        return x + h


class VisuomotorHead(nnx.Module):
    """`compute_loss(rng, obs, actions)` and `sample_actions(rng, obs)` over observations of pixels (`obs.images`
    uint8 [B, 2, H, W, 3]), text rows and, where the shape reads it, `obs.proprio` [B, 8]: the interface of the
    ViPRA heads (models/video_action_head.py), so training, the closed loop and `Policy` treat it alike."""

    def __init__(self, shape: VisuomotorShape, *, flow: FlowMatching | None = None, rngs: nnx.Rngs):
        self.shape = shape
        self.action = shape.action
        self.flow = flow or FlowMatching()
        f = shape.feature_dim
        self.encoder = ImageEncoder(shape.encoder, rngs=rngs)
        per_frame = shape.encoder.feature_dim
        if shape.text_encoder == "bpe":
            self.text_embed = nnx.Embed(shape.text_vocab, f, rngs=rngs)
        else:
            self.text_proj = nnx.Linear(MINILM_WIDTH, f, rngs=rngs)
        if shape.proprio_dim:
            self.proprio_stats = ProprioStats(
                jnp.stack([jnp.zeros(shape.proprio_dim), jnp.ones(shape.proprio_dim)]).astype(jnp.float32)
            )
        obs_in = 2 * per_frame + f + shape.proprio_dim
        self.obs_mlp1 = nnx.Linear(obs_in, f, rngs=rngs)
        self.obs_mlp2 = nnx.Linear(f, f, rngs=rngs)
        d = shape.denoiser_width
        self.time_mlp1 = nnx.Linear(d, d, rngs=rngs)
        self.time_mlp2 = nnx.Linear(d, d, rngs=rngs)
        self.action_in = nnx.Linear(shape.action_dim, d, rngs=rngs)
        self.film_blocks = nnx.List(
            [FiLMBlock(d, f + d, shape.denoiser_kernel, shape.groups, rngs=rngs) for _ in range(shape.denoiser_blocks)]
        )
        self.action_out = nnx.Linear(d, shape.action_dim, rngs=rngs)

    @property
    def reads_proprio(self) -> bool:
        return self.shape.proprio_dim > 0

    def set_proprio_stats(self, mean: Float[Array, " P"], std: Float[Array, " P"]) -> None:
        self.proprio_stats[...] = jnp.stack([jnp.asarray(mean), jnp.asarray(std)]).astype(jnp.float32)

    # ------------------------------------------------------------ the observation feature

    def text_feature(self, text: Text) -> Float[Array, "B F"]:
        valid = text.valid.astype(jnp.float32)[..., None]
        h = self.text_embed(text.ids) if self.shape.text_encoder == "bpe" else self.text_proj(text.features)
        return (h * valid).sum(1) / jnp.maximum(valid.sum(1), 1.0)

    def observe(self, obs: Observation, pixels: Float[Array, "B 2 H W 3"] | None = None) -> Float[Array, "B F"]:
        """The conditioning feature of an observation; `pixels` (in [0, 1]) replace `obs.images` where given (the
        augmented training frames)."""
        x = to_unit(obs.images) if pixels is None else pixels
        b = x.shape[0]
        frames = self.encoder(x.reshape(b * 2, *x.shape[2:])).reshape(b, -1)
        parts = [frames, self.text_feature(obs.text)]
        if self.reads_proprio:
            if obs.proprio is None:
                raise ValueError("visuomotor policy: this policy reads proprio, but the observation has none")
            stats = self.proprio_stats[...]
            parts.append((obs.proprio.astype(jnp.float32) - stats[0]) / stats[1])
        h = jax.nn.mish(self.obs_mlp1(jnp.concatenate(parts, axis=-1)))
        return self.obs_mlp2(h)

    # ------------------------------------------------------------ the denoiser

    def velocity(
        self, feature: Float[Array, "B F"], x: Float[Array, "B H A"], t: Float[Array, " B"]
    ) -> Float[Array, "B H A"]:
        d = self.shape.denoiser_width
        te = self.time_mlp2(jax.nn.mish(self.time_mlp1(time_embedding(t, d))))
        cond = jnp.concatenate([feature, te], axis=-1)
        h = self.action_in(x)
        for block in self.film_blocks:
            h = block(h, cond)
        return self.action_out(h).astype(jnp.float32)

    def compute_loss(
        self, rng: Array, obs: Observation, actions: Actions, pixels: Float[Array, "B 2 H W 3"] | None = None
    ) -> tuple[Float[Array, ""], dict]:
        fm = self.flow
        k_t, k_eps = jax.random.split(rng)
        a = actions.chunk.astype(jnp.float32)
        t = sample_time(k_t, a.shape[0], fm)
        eps = jax.random.normal(k_eps, a.shape)
        x_t = (1 - (1 - fm.sigma_min) * t)[:, None, None] * eps + t[:, None, None] * a
        target = a - (1 - fm.sigma_min) * eps
        v = self.velocity(self.observe(obs, pixels), x_t, t)
        loss = jnp.mean((v - target) ** 2)
        return loss, {"fm": loss, "loss": loss}

    def sample_actions(self, rng: Array, obs: Observation) -> Float[Array, "B H A"]:
        """Normalised chunks; `rng` one key, or one per example (so a sample does not depend on its batch)."""
        feature = self.observe(obs)
        shape = (obs.batch_size, self.shape.horizon, self.shape.action_dim)
        noise = self.flow.noise_scale * standard_normal(rng, shape)
        return sampling.euler_integrate(
            lambda x, t: self.velocity(feature, x, t), noise, self.flow.steps, self.flow.unroll
        )
