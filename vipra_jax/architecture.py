"""The networks' architecture fields, declared once: each class is a config part (`latent.model`,
`tokenizer.model`, `finetune.model`, the decoder of `pretrain.model`, the architecture of `finetune.visuomotor`) and
the base of its model's shape (`LAMShape`, `TokenizerShape`, `ActionShape`, `TransformerShape`, `VisuomotorShape` in
`vipra_jax.models`), which adds only what comes
from elsewhere (the frame size from `data.image_size`, the action size from `data.action_dim`, vocabulary sizes
from the input artifacts). A field's bound is on its annotation
(`vipra_jax.fields`), so a preset, an override and a shape file read from an artifact meet the same rule.

Data only (no numpy, no jax): the config schema and the models both read it (docs/architecture.md).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Annotated, Literal

from vipra_jax.fields import INT_MAX, AtLeast1, Bounds, Check, Counts, Fraction, Positive

AtLeast2 = Annotated[int, Bounds(2, INT_MAX, "at least 2")]


@dataclass(frozen=True)
class LatentModelConfig:
    """The LAM's architecture: `LAMShape(image_size=data.image_size, **these)` (docs/sources.md §1)."""

    patch_size: AtLeast1 = 8
    dim: AtLeast1 = 32
    vit_depth: AtLeast1 = 1  # per-frame DINOv2-shaped encoder (official: ViT-B/14, 12 blocks)
    vit_heads: AtLeast1 = 2
    vit_registers: int = 0
    enc_depth: AtLeast1 = 1
    dec_depth: AtLeast1 = 1
    heads: AtLeast1 = 2
    dim_head: AtLeast1 = 16
    peg: bool = True
    quant_dim: AtLeast1 = 32
    codebook_size: AtLeast2 = 8
    code_grid: AtLeast1 = 2  # code_grid**2 codes per transition (paper: 4x4 = 16)
    # What the decoder sees when it predicts frame t+1: "clip" (official) frames 0..t, causally, so it can carry the
    # clip's motion forward without the codes; "previous" frame t alone, so the motion can only come from the codes
    # (docs/latent_collapse.md).
    decoder_context: Literal["clip", "previous"] = "clip"
    # How the PEG and code-grid convolutions treat time (docs/latent_actions.md): "zeros" (official) pads the clip's
    # ends with zeros, so a transition's latent depends on its place in the clip whatever the frames show;
    # "replicate" pads with copies of the end frames, "none" uses 1x3x3 kernels: a still clip's latent is then the
    # same at every transition index.
    time_padding: Literal["zeros", "replicate", "none"] = "zeros"
    # Quantise the change of the encoder's tokens from frame t to t+1 (LAPA) instead of frame t+1's tokens (official).
    quantize_delta: bool = False
    # Predict frame t+1 as frame t plus a zero-initialised correction, so training starts at the copy and the loss is
    # about the change (official: the decoder renders the whole frame).
    residual_decoder: bool = False
    # The attention kernel of the ST-transformers (vipra_jax.models.attention): "xla", or "cudnn" where cuDNN
    # takes the call; the LAM computes in float32, which cuDNN does not take, so today "cudnn" runs XLA's path.
    attention: Literal["xla", "cudnn"] = "xla"


FSQ_LEVELS = Check(lambda levels: all(v >= 2 for v in levels), "FSQ levels of at least 2")


@dataclass(frozen=True)
class TokenizerModelConfig:
    """The image tokenizer's architecture: `TokenizerShape(image_size=data.image_size, **these)`."""

    # FSQ levels per latent channel; codebook size = their product
    levels: Annotated[tuple[int, ...], FSQ_LEVELS] = (4, 4, 4)
    channels: AtLeast1 = 32
    downsample: AtLeast1 = 8  # image_size / downsample tokens per side (a power of 2)
    res_blocks: AtLeast1 = 1
    patch: AtLeast1 = (
        1  # pixels folded into channels per side before the first conv: patch 2 makes a CPU step ~6x cheaper
    )


@dataclass(frozen=True)
class ActionModelConfig:
    """The action head's architecture: `ActionShape(action_dim=data.action_dim, **these)`."""

    head: Literal["fm", "ar"] = "fm"  # flow matching (ViPRA-FM) or action bins (ViPRA-AR)
    action_chunk: AtLeast1 = 14  # actions per chunk, at finetuning and inference (1: the -AC ablation); <= data.horizon
    action_attention: Literal["causal", "bidirectional"] = "causal"  # FM action block: ViPRA causal, pi0 bidirectional
    bins: AtLeast2 = 256  # AR: quantile bins per action dimension
    future_frame_loss: bool = False  # +SP3: the future frame before the actions: its CE, generated at inference
    dropout: Fraction = 0.1  # in the noisy-action encoder
    # Pixels beside the tokens (docs/differences.md, "The policy's pixel tokens"): "resnet" runs frames t-1 and t
    # through the baseline's GroupNorm ResNet + spatial-softmax encoder (models/pixel_encoder.py) and projects
    # them to `pixel_tokens` extra prefix tokens after frame t's; "none" is the paper's token-only prefix. The
    # `pixel_*` fields are the encoder's layout (the baseline's defaults); while pixel_encoder is "none" none of
    # them enters an artifact id (config.hashed), so configs that never set them keep their ids.
    pixel_encoder: Literal["none", "resnet"] = "none"
    pixel_tokens: AtLeast1 = 4  # prefix tokens the two frames' features are projected to
    pixel_widths: Counts = (8, 16)  # channels per ResNet stage; each stage after the first halves the size
    pixel_blocks: AtLeast1 = 1  # basic residual blocks per stage
    pixel_groups: AtLeast1 = 4  # GroupNorm groups (every width a multiple of it)
    pixel_stem_stride: AtLeast1 = 1
    pixel_keypoints: AtLeast1 = 16  # spatial-softmax keypoints per frame
    # What the prefix's image-token positions carry (a diagnostic: docs/design.md, "Blank image tokens"): "read", frames
    # t-1 and t's tokens (the paper's); "blank", token 0 in every one of them, in training and in the loop, so the
    # policy sees the frames only through its pixel encoder (or not at all without one). Out of every id while
    # "read" (config._OFF_SWITCHES), and out of action.json
    image_tokens: Literal["read", "blank"] = "read"


@dataclass(frozen=True)
class TransformerModelConfig:
    """The video model's decoder: the first fields of `pretrain.model` (`VideoModelConfig` adds the text and chunk
    fields), and `TransformerShape` (vipra_jax/models/transformer.py) field for field."""

    width: AtLeast1 = 64
    depth: AtLeast1 = 2
    heads: AtLeast1 = 4
    kv_heads: AtLeast1 = 4  # < heads: grouped-query attention
    mlp_dim: AtLeast1 = 128
    head_dim: int = 0  # 0: width // heads
    rope_theta: Positive = 10_000.0
    norm_eps: Positive = 1e-5
    dtype: Literal["float32", "bfloat16"] = "float32"  # compute dtype (bf16 on GPU); parameters stay f32
    scan_layers: bool = True
    remat: Literal["none", "full", "dots"] = "none"
    # The attention kernel (docs/design.md, "Attention kernels"): "xla" einsum-softmax-einsum, or "cudnn" fused flash
    # attention where cuDNN takes the call (CUDA, bf16/fp16), XLA's elsewhere. The policy inherits it via model.json.
    attention: Literal["xla", "cudnn"] = "xla"


@dataclass(frozen=True)
class VisuomotorModelConfig:
    """The pixel baseline's architecture (docs/baseline.md): the fields of `finetune.visuomotor` that
    `VisuomotorShape` (vipra_jax/models/visuomotor_head.py) is built from as they are; `VisuomotorConfig` adds the
    training fields, the shape the frame size, the chunk and the vocabulary and proprio sizes."""

    widths: Counts = (8, 16)  # channels per ResNet stage; every stage after the first halves the size
    blocks: AtLeast1 = 1  # basic residual blocks per stage (2 with 4 stages: ResNet-18's layout)
    groups: AtLeast1 = 4  # GroupNorm groups (every width a multiple of it)
    stem_stride: AtLeast1 = 1  # the first conv's stride (64 px frames keep their resolution for the small objects)
    keypoints: AtLeast1 = 16  # spatial-softmax keypoints per frame (Diffusion Policy's pooling): 2 numbers each
    feature_dim: AtLeast1 = 64  # the observation feature that conditions the denoiser
    text_encoder: Literal["minilm", "bpe"] = "minilm"  # the instruction as the other policies get it
    text_len: AtLeast1 = 16
    denoiser_width: AtLeast1 = 64
    denoiser_blocks: AtLeast1 = 2  # FiLM residual 1D-conv blocks over the chunk's time axis
    denoiser_kernel: AtLeast1 = 5
