"""Configs as code: one frozen dataclass per pipeline stage, nested `model` / `optim` / `run` / `runtime` parts,
typed dotted overrides at any depth. The presets (`tiny`, `cpu`, `small`, `paper`) are in `vipra_jax.presets`.

A `Config` holds one section per stage (docs/stages.md, "Configs"). A training section (`latent`, `tokenizer`,
`pretrain`, `finetune`) holds
- `model`: the architecture, the fields its model's shape is built from (`vipra_jax.loaders`: `lam`, `tokenizer`,
  `video_model`, `policy`), so an architecture field is declared once, here;
- `optim`: the optimiser (one `OptimConfig` type for every section);
- `run`: what the run computes besides them: steps, batch size, device layout, log rows;
- `runtime`: how the run is carried out, never what it computes (checkpoint cadence, streaming, prefetch). It is left
  out of artifact ids (`hashed`), so e.g. `--latent.runtime.stream true` reuses the in-memory artifact.
A stage's artifact id covers only the parts it declares, so changing `finetune.optim.lr` never invalidates a
`latent` artifact. Overrides are dotted keys (`latent.optim.lr=3e-4`, `pretrain.model.depth=12`), parsed against
the field's annotated type; unknown keys and values of the wrong type are refused with the key's name and, for a
key that is not there, the closest one at any depth (`latent.lr`: did you mean latent.optim.lr?).
"""

from __future__ import annotations

import dataclasses
import difflib
import functools
import math
import types
import typing
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any, Literal

from vipra_jax.registry.tasks import task_names

SIMPLER_TASKS = task_names()  # the task registry's (vipra_jax/registry/tasks.py), in its order
EVAL_VARIANTS = ("grid", "random", "held_out")  # vipra_jax.envs.tasks.VARIANTS (tests/test_config.py checks)


class ConfigError(ValueError):
    """A config key or value that cannot be accepted; the message names the key."""


# ---------------------------------------------------------------------------------------------- shared parts


@dataclass(frozen=True)
class OptimConfig:
    """AdamW with global-norm clipping and a linear warm-up (`vipra_jax.train.optim.build_optimizer`)."""

    lr: float = 1e-3
    warmup_steps: int = 0
    weight_decay: float = 0.0
    max_grad_norm: float = 1.0  # 0: no clipping
    b1: float = 0.9
    b2: float = 0.999


@dataclass(frozen=True)
class RunConfig:
    """A training run's length, batch and device layout, and its log rows."""

    steps: int = 30
    batch_size: int = 8
    fsdp: int = 1  # devices per parameter shard (mesh ('data', 'fsdp') over every local device)
    # rows of `metrics.jsonl`, which is part of the payload (and the last row is the manifest's train metrics)
    log_every: int = 5
    # parameter snapshots kept at these optimiser steps (increasing, below `steps`; the final weights are the
    # artifact's own): `vipra_jax.train.snapshots`; finetune stores them as `snapshots/step_NNNNN/params.npz`
    snapshot_steps: tuple[int, ...] = ()


@dataclass(frozen=True)
class Runtime:
    """Base of every `runtime` part: how a build is carried out, never what it computes; left out of artifact ids.

    A field belongs here only if no value of it changes a payload byte. Inference batch sizes do not qualify:
    batched matmuls and convolutions round differently at another batch size (the LAM's latents move by ulps),
    so `latent.label_batch` and `tokenizer.token_batch` stay in the id."""


@dataclass(frozen=True)
class TrainRuntime(Runtime):
    """Checkpointing of a training run (a killed run resumes bit for bit from any checkpoint)."""

    checkpoint_every: int = 10
    max_to_keep: int = 2


@dataclass(frozen=True)
class CorpusRuntime(TrainRuntime):
    """A training run over episode files: in memory or streamed (the same batches either way), prefetched."""

    stream: bool = False  # read from the episode files on demand instead of loading the corpus into memory
    prefetch: int = 2  # batches prepared on a thread ahead of the training step (0: none)


@dataclass(frozen=True)
class IngestRuntime(Runtime):
    prefetch: int = 4  # episodes decoded ahead of the writer (bounded: memory holds at most this many)


# ---------------------------------------------------------------------------------------------- model parts


@dataclass(frozen=True)
class LatentModelConfig:
    """The LAM's architecture: `LAMShape(image_size=data.image_size, **these)` (docs/sources.md §1)."""

    patch_size: int = 8
    dim: int = 32
    vit_depth: int = 1  # per-frame DINOv2-shaped encoder (official: ViT-B/14, 12 blocks)
    vit_heads: int = 2
    vit_registers: int = 0
    enc_depth: int = 1
    dec_depth: int = 1
    heads: int = 2
    dim_head: int = 16
    peg: bool = True
    quant_dim: int = 32
    codebook_size: int = 8
    code_grid: int = 2  # code_grid**2 codes per transition (paper: 4x4 = 16)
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


@dataclass(frozen=True)
class TokenizerModelConfig:
    """The image tokenizer's architecture: `TokenizerShape(image_size=data.image_size, **these)`."""

    levels: tuple[int, ...] = (4, 4, 4)  # FSQ levels per latent channel; codebook size = their product
    channels: int = 32
    downsample: int = 8  # image_size / downsample tokens per side (a power of 2)
    res_blocks: int = 1
    patch: int = 1  # pixels folded into channels per side before the first conv: patch 2 makes a CPU step ~6x cheaper


@dataclass(frozen=True)
class VideoModelConfig:
    """The video model's architecture: the `TransformerShape` fields, the `VideoModelShape` fields that are not
    vocabulary sizes (those come from the input artifacts), and the BPE vocabulary to train (text_encoder=bpe)."""

    width: int = 64
    depth: int = 2
    heads: int = 4
    kv_heads: int = 4  # < heads: grouped-query attention
    mlp_dim: int = 128
    head_dim: int = 0  # 0: width // heads
    rope_theta: float = 10_000.0
    norm_eps: float = 1e-5
    dtype: Literal["float32", "bfloat16"] = "float32"  # compute dtype (bf16 on GPU); parameters stay f32
    scan_layers: bool = True
    remat: Literal["none", "full", "dots"] = "none"
    # The attention kernel (docs/design.md, "Attention kernels"): "xla" einsum-softmax-einsum, or "cudnn" fused flash
    # attention where cuDNN takes the call (CUDA, bf16/fp16), XLA's elsewhere. The policy inherits it via model.json.
    attention: Literal["xla", "cudnn"] = "xla"
    text_encoder: Literal["minilm", "bpe"] = "minilm"
    text_len: int = 16  # text positions (padded/truncated)
    bpe_vocab: int = 384  # BPE vocabulary trained on the instructions (text_encoder=bpe)
    latent_chunk: int = 14  # latent transitions in the chunk (1: the -AC ablation); <= data.horizon
    future_frame: bool = True  # False: the -SP2 ablation (no future frame tokens, no latent-state loss)
    latent_actions: bool = True  # False: the -LA ablation (no latent action tokens, no latent-action loss)


@dataclass(frozen=True)
class ActionModelConfig:
    """The action head's architecture (`ActionShape`: `head` is its `kind`, `action_chunk` its `horizon`)."""

    head: Literal["fm", "ar"] = "fm"  # flow matching (ViPRA-FM) or action bins (ViPRA-AR)
    action_chunk: int = 14  # actions per chunk, at finetuning and inference (1: the -AC ablation); <= data.horizon
    action_attention: Literal["causal", "bidirectional"] = "causal"  # FM action block: ViPRA causal, pi0 bidirectional
    bins: int = 256  # AR: quantile bins per action dimension
    future_frame_loss: bool = False  # +SP3: the future frame before the actions: its CE, generated at inference
    dropout: float = 0.1  # in the noisy-action encoder
    # Pixels beside the tokens (docs/differences.md, "The policy's pixel tokens"): "resnet" runs frames t-1 and t
    # through the baseline's GroupNorm ResNet + spatial-softmax encoder (models/pixel_encoder.py) and projects
    # them to `pixel_tokens` extra prefix tokens after frame t's; "none" is the paper's token-only prefix. The
    # `pixel_*` fields are the encoder's layout (the baseline's defaults); while pixel_encoder is "none" none of
    # them enters an artifact id (config.hashed), so configs that never set them keep their ids.
    pixel_encoder: Literal["none", "resnet"] = "none"
    pixel_tokens: int = 4  # prefix tokens the two frames' features are projected to
    pixel_widths: tuple[int, ...] = (8, 16)  # channels per ResNet stage; each stage after the first halves the size
    pixel_blocks: int = 1  # basic residual blocks per stage
    pixel_groups: int = 4  # GroupNorm groups (every width a multiple of it)
    pixel_stem_stride: int = 1
    pixel_keypoints: int = 16  # spatial-softmax keypoints per frame


def _optim(**kw: Any) -> Any:
    return field(default_factory=functools.partial(OptimConfig, **kw))


def _run(**kw: Any) -> Any:
    return field(default_factory=functools.partial(RunConfig, **kw))


def _part(cls: type) -> Any:
    return field(default_factory=cls)


@dataclass(frozen=True)
class VisuomotorConfig:
    """The calibrating baseline (`finetune.init visuomotor`, docs/baseline.md): raw pixels through a GroupNorm ResNet,
    the instruction pooled, optionally the proprio vector, and a FiLM 1D-conv flow-matching head over the chunk
    (`vipra_jax.models.visuomotor_head`). Its flow settings, chunk, demos and validation windows are the `finetune`
    section's, as ViPRA-FM's; its optimiser and run are its own."""

    widths: tuple[int, ...] = (8, 16)  # channels per ResNet stage; every stage after the first halves the size
    blocks: int = 1  # basic residual blocks per stage (2 with 4 stages: ResNet-18's layout)
    groups: int = 4  # GroupNorm groups (every width a multiple of it)
    stem_stride: int = 1  # the first conv's stride (64 px frames keep their resolution for the small objects)
    keypoints: int = 16  # spatial-softmax keypoints per frame (Diffusion Policy's pooling): 2 numbers each
    feature_dim: int = 64  # the observation feature that conditions the denoiser
    proprio: bool = False  # read the 8-D proprio (TCP xyz, quaternion, gripper); ViPRA's policies never do
    text_encoder: Literal["minilm", "bpe"] = "minilm"  # the instruction as the other policies get it
    text_len: int = 16
    bpe_vocab: int = 384
    denoiser_width: int = 64
    denoiser_blocks: int = 2  # FiLM residual 1D-conv blocks over the chunk's time axis
    denoiser_kernel: int = 5
    # training-frame augmentation: "shift" (pad by shift_pad, random crop back; the same shift for frames t-1 and
    # t), "official" (finetune.augment's crop-resize + colour jitter, each image on its own), or "none"
    augment: Literal["none", "shift", "official"] = "shift"
    shift_pad: int = 4
    # its own optimiser and run (a pixel policy trained from scratch wants its own recipe); checkpoints follow
    # finetune.runtime
    optim: OptimConfig = _optim(lr=3e-4, max_grad_norm=1.0)
    run: RunConfig = _run(batch_size=8)


# ---------------------------------------------------------------------------------------------- sections


@dataclass(frozen=True)
class DataConfig:
    """Frames, horizons and encodings shared by every stage that reads episodes."""

    image_size: int = 64  # square frames, pixels
    camera: str = "3rd_view"
    fps: float = 5.0  # SIMPLER Bridge control rate
    horizon: int = 14  # H: future frame t+H and action chunk t..t+H-1
    action_dim: int = 7  # dx dy dz droll dpitch dyaw gripper
    # How episodes store frames: png is lossless, so training sees the pixels the closed loop renders; jpeg
    # (at jpeg_quality) is smaller but moves 64 px renders' pixels by up to 145/255 and flips ~8 % of image tokens.
    frame_format: Literal["png", "jpeg"] = "png"
    jpeg_quality: int = 90


@dataclass(frozen=True)
class CollectConfig:
    """Data collection in the MJX WidowX suite (randomised variant; the held-out variant is never collected)."""

    tasks: tuple[str, ...] = SIMPLER_TASKS
    video_episodes_per_task: int = 1  # actionless: the robot solving the task (scripted expert)
    hand_episodes_per_task: int = 1  # actionless: a second embodiment, a floating two-finger hand, solving it
    play_episodes: int = 2  # actionless: the robot moving at random (smooth play)
    demo_episodes: int = 4  # with actions, tasks in turn: the finetuning demonstrations
    val_demo_episodes: int = 2  # more demos, for validation only: finetuning's held-out chunk MSE is scored on them
    max_steps: int = 20  # control steps per recorded episode (SIMPLER evaluates 60, eggplant 120)
    num_envs: int = 8  # worlds per batched rollout
    noise: float = 1.0  # scale of the expert's speed/waypoint/pause variation


@dataclass(frozen=True)
class LatentConfig:
    """Latent action model (LAQ): ViT + ST-transformer IDM encoder, NSVQ, causal FiLM decoder (docs/sources.md §1)."""

    model: LatentModelConfig = _part(LatentModelConfig)
    optim: OptimConfig = _optim(max_grad_norm=6.0)
    run: RunConfig = _run(batch_size=8)
    runtime: CorpusRuntime = _part(CorpusRuntime)
    frames: int = 4  # frames per training clip (official 8)
    frame_stride: int = 1  # steps between clip frames (official: SSv2 2, robot data 1)
    # Sampling weights of the `videos`, `videos_2`, `videos_3` inputs (a weighted corpus, e.g. robot + human
    # clips); empty: one source, or every clip of every source equally likely.
    mix_weights: tuple[float, ...] = ()
    discard_threshold: float = 0.015
    max_codebook_update_step: int = 120_000  # the official replacement schedule is scaled to end here
    # Where a dead code restarts: "copy" of a used code (official), or "latent": a continuous latent of the current
    # batch (docs/latent_collapse.md: the official copies are exact float32 duplicates and revive nothing).
    code_restart: Literal["copy", "latent"] = "latent"
    holdout_every: int = 10  # every n-th video episode is held out of training; code statistics are measured on it
    # Quality gate on the held-out code statistics: a codebook below this perplexity, or with a code unused, has
    # collapsed; on_collapse says whether the stage warns (the artifact is still built) or refuses.
    min_perplexity: float = 4.0
    # ... or whose codes ignore the motion: this share or more of the held-out codes equal those of the same clips
    # held still (the `cpu` LAM that fooled the perplexity gate: 0.987; a random-init LAM: 0.91)
    max_static_agreement: float = 0.8
    on_collapse: Literal["warn", "refuse"] = "warn"
    # Gate on the decoder, on the same held-out clips (docs/latent_actions.md): its L1 must be below this multiple of
    # copy-L1 (predicting frame t+1 by frame t), and the L1 with the codes shuffled across transitions at least
    # `min_shuffled_l1_ratio` times the L1 with the true codes (the decoder needs the codes); on_decoder_gate says
    # whether a failure warns (the artifact is still built) or refuses.
    max_l1_over_copy: float = 1.0
    min_shuffled_l1_ratio: float = 1.1
    on_decoder_gate: Literal["warn", "refuse"] = "warn"
    # Extra L1 weight on the pixels that change from frame t to t+1 by more than 2/255 (0: plain L1, official).
    changed_pixel_weight: float = 0.0
    # The pixel term of the loss: "l1" (official) or "mse" (squared error; its optimum is the conditional mean, so a
    # decoder that starts at the copy is pulled towards codes that carry any motion at all; L1 is still logged).
    pixel_loss: Literal["l1", "mse", "berhu"] = "l1"
    # berHu's knee: the pixel term is |e| up to it and (e^2 + c^2) / 2c beyond (docs/latent_actions.md)
    berhu_threshold: float = 0.05
    lpips_weight: float = 0.5
    lpips_net: Literal["alex", "vgg"] = "alex"
    flow_weight: float = 0.1  # 0 switches the flow-consistency term off (the ablation)
    flow_kickin_step: int = 60_000
    flow_warmup_steps: int = 10_000
    flow_method: Literal["horn_schunck", "lucas_kanade"] = "horn_schunck"
    flow_levels: int = 3
    flow_warps: int = 3
    flow_iters: int = 30
    pretrained_encoder: str = ""  # a DINOv2 checkpoint (.safetensors/.npz, DINOv2 key layout) for the per-frame ViT
    pretrained_lr_mult: float = 0.1  # learning-rate multiplier of a pretrained encoder (official)
    label_batch: int = 16  # windows per labelling call
    # LAOM-style action supervision (docs/latent_actions.md, "A little action supervision"): with `action_weight`
    # > 0 the stage takes the optional `demos` input, and every step adds `action_batch_size` clips of the first
    # `action_demos` (a fraction) of its training episodes, seeded, to the batch: they go through the same LAM loss,
    # plus `action_weight` times the MSE of a head (linear, or one hidden layer of `action_hidden` units) from each
    # transition's continuous latent to its normalised action (for a frame stride k, the sum of the k actions
    # between the two frames, the gripper the last command). While the weight is 0 these keys stay out of ids.
    action_weight: float = 0.0
    action_demos: float = 1.0
    action_batch_size: int = 4
    action_hidden: int = 0


@dataclass(frozen=True)
class TokenizerConfig:
    """Image tokenizer trained in-project: conv autoencoder + FSQ (frames -> grid of discrete tokens)."""

    model: TokenizerModelConfig = _part(TokenizerModelConfig)
    optim: OptimConfig = _optim(max_grad_norm=1.0)
    run: RunConfig = _run(batch_size=16)  # frames per step
    runtime: CorpusRuntime = _part(CorpusRuntime)
    lpips_weight: float = 0.0  # perceptual term (AlexNet-LPIPS) on top of L1
    holdout_every: int = 10  # every n-th episode is held out of training; PSNR and code usage are measured on them
    token_batch: int = 64  # frames per tokenizing call (also the held-out evaluation's)


@dataclass(frozen=True)
class PretrainConfig:
    """LLaMA-style model over [text][frame t-1][frame t][frame t+H][latent chunk] (docs/sources.md §2)."""

    model: VideoModelConfig = _part(VideoModelConfig)
    optim: OptimConfig = _optim(max_grad_norm=1.0)
    run: RunConfig = _run(batch_size=8)
    runtime: TrainRuntime = _part(TrainRuntime)
    # Sampling weights of the (`videos`, `labels`, `image_tokens`) and (`videos_2`, `labels_2`, `image_tokens_2`)
    # inputs; empty: one source, or every window of both equally likely.
    mix_weights: tuple[float, ...] = ()
    latent_action_weight: float = 0.48
    latent_state_weight: float = 0.48
    text_weight: float = 0.02  # BPE text CE; MiniLM features are inputs only, so it has no text loss
    init_from: str = ""  # a Hugging Face LLaMA checkpoint (safetensors, optionally sharded) for the decoder
    holdout_every: int = 10  # every n-th episode is held out; validation losses are measured on them
    eval_windows: int = 64


@dataclass(frozen=True)
class FinetuneConfig:
    """Action decoder over the pretrained model: flow matching (ViPRA-FM) or action bins (ViPRA-AR)."""

    # pretrained: the video model's weights; scratch: same architecture, random init (Scratch-FM/AR); visuomotor:
    # the calibrating pixel policy of `visuomotor` (its own stage, reading only what it uses)
    init: Literal["pretrained", "scratch", "visuomotor"] = "pretrained"
    model: ActionModelConfig = _part(ActionModelConfig)
    optim: OptimConfig = _optim(max_grad_norm=1.0)
    run: RunConfig = _run(batch_size=8)
    runtime: TrainRuntime = _part(TrainRuntime)
    future_frame_weight: float = 1.0
    num_demos: int = 4  # training demos used (the first n of the artifact's training split), 0 = all
    # Euler steps of the chunks the stage's own validation samples (`eval.json`, `val/*` metrics: the artifact's,
    # so in its id). Inference is the eval's choice (`eval.flow_steps`, `vipra serve --eval.flow_steps`); this is
    # only its default there ("the policy's own"). Training never integrates
    val_flow_steps: int = 10
    # start from the pretrain artifact's snapshot at this step (pretrain.run.snapshot_steps); 0: its final weights.
    # The pretraining budget curve: one pretrain run, a finetune from each snapshot
    pretrain_step: int = 0
    time_beta_a: float = 1.5  # B ~ Beta(a, b), t = (1 - sigma_min)(1 - B); x_t = (1 - (1 - sigma) t) eps + t a
    time_beta_b: float = 1.0
    sigma_min: float = 0.001
    # random crop-resize + colour jitter of the training frames before tokenising (official img_aug); never at eval
    augment: bool = False
    eval_windows: int = 32  # windows of the validation demos whose sampled chunks are scored
    visuomotor: VisuomotorConfig = _part(VisuomotorConfig)  # read by `finetune_visuomotor` only


@dataclass(frozen=True)
class EvalConfig:
    """Closed-loop evaluation on the four SIMPLER Bridge tasks (`evals/closed_loop.py`), on device, batched."""

    tasks: tuple[str, ...] = SIMPLER_TASKS
    variants: tuple[str, ...] = ("grid",)  # grid (SIMPLER's 24 layouts), random (training look), held_out
    episodes: int = 2  # per task and variant (grid ids cycle 0..23; SIMPLER: 24)
    seeds: int = 1  # k: every episode is run k times with another policy seed (and another draw off the grid)
    max_steps: int = 30  # episode length cap; 0: SIMPLER's (60, eggplant 120). Tiny demos last 20 steps
    # actions executed per chunk before replanning (14: open loop); <= finetune.model.action_chunk
    execute_steps: int = 7
    num_envs: int = 8  # episodes simulated at once
    segment_steps: int = 30  # control steps per compiled call (SIMPLER's episodes last 60, eggplant 120)
    record_per_batch: int = 8  # episodes per batch whose frames are kept (montage candidates)
    montage_episodes: int = 8  # successes and failures in `montage.mp4`
    smoothness_episodes: int = 16  # executed action sequences kept in `actions.npz` for the smoothness figure
    # Eval-time knobs, never retraining (`vipra_jax.loaders.policy.load_policy`; the eval's choice wins):
    snapshot_step: int = 0  # the finetune snapshot to evaluate (one of finetune.run.snapshot_steps); 0: the final
    # FM Euler steps at sampling; 0: the policy's own, the steps its validation used (`finetune.val_flow_steps`;
    # `finetune.flow_steps` in the manifest of a policy built before that field was renamed)
    flow_steps: int = 0
    noise: float = 1.0  # FM initial-noise scale: 1 samples, 0 integrates from zero noise (the mean action)
    # The funnel (`vipra_jax.envs.metrics.funnel_step`): reached = TCP within `reach_distance` m of the source's
    # centre of mass; lifted = grasped with the source `lift_height` m above where it settled
    reach_distance: float = 0.03
    lift_height: float = 0.02
    # at each replan, ask the scripted expert for its action in the reached state and score the executed first
    # action against it (`evals.closed_loop.ExpertQuery`); costs one expert step per replan
    expert_actions: bool = False


@dataclass(frozen=True)
class SimConfig:
    """The engine that steps the Bridge physics in `collect` and `eval` (both read this section)."""

    # mjx: MJX, jitted with the rest (GPU); native: MuJoCo C on CPU threads between jitted JAX halves, for machines
    # without a GPU (`vipra_jax/envs/native.py`). The same tasks, controller and metrics; trajectories differ by
    # float32-vs-float64 and collider details (benchmarks/RESULTS.md, "Native physics").
    backend: Literal["mjx", "native"] = "mjx"
    threads: int = 0  # native: worker threads, 0 = every CPU core; results are bit-identical at any count


@dataclass(frozen=True)
class IngestConfig:
    """Bringing outside data in: LeRobot datasets and folders of video clips -> MCAP episodes (`vipra ingest`)."""

    camera: str = ""  # LeRobot image/video feature; "" = the first one in info.json
    action_key: str = "action"
    state_key: str = "observation.state"  # "" = no proprio
    actions: Literal["delta", "absolute"] = "delta"  # how actions are resampled: summed over a step, or picked
    keep_actions: bool = True  # False: an actionless `videos` artifact even from a dataset with actions
    video_stride: int = 2  # raw video folders: keep every n-th frame (official SSv2: 2)
    use_template: bool = False  # SSv2: the instruction is the template ("Pushing [something]") not the label
    embodiment: str = ""  # stored in each episode's metadata; "" = "lerobot" / "human"
    min_steps: int = 15  # episodes shorter than this after resampling (a window: H + 1) are skipped
    on_error: Literal["skip", "refuse"] = "skip"  # a bad episode: skip it (counted in the manifest) or stop
    runtime: IngestRuntime = _part(IngestRuntime)


@dataclass(frozen=True)
class Config:
    preset: str = "tiny"
    data: DataConfig = _part(DataConfig)
    collect: CollectConfig = _part(CollectConfig)
    latent: LatentConfig = _part(LatentConfig)
    tokenizer: TokenizerConfig = _part(TokenizerConfig)
    pretrain: PretrainConfig = _part(PretrainConfig)
    finetune: FinetuneConfig = _part(FinetuneConfig)
    eval: EvalConfig = _part(EvalConfig)
    physics: SimConfig = _part(SimConfig)
    ingest: IngestConfig = _part(IngestConfig)


SECTIONS = tuple(f.name for f in dataclasses.fields(Config) if f.name != "preset")


def preset(name: str) -> Config:
    """The named preset (`vipra_jax.presets`)."""
    from vipra_jax.presets import PRESETS  # noqa: PLC0415  (the presets are built from this module's classes)

    if name not in PRESETS:
        raise ConfigError(f"preset: unknown preset {name!r}; expected one of {sorted(PRESETS)}")
    return PRESETS[name]()


# ---------------------------------------------------------------------------------------------- the schema


def _is_part(tp: Any) -> bool:
    """A nested config class (a section or a part of one), as opposed to a value type."""
    return isinstance(tp, type) and dataclasses.is_dataclass(tp)


@functools.cache
def _fields(cls: type) -> dict[str, Any]:
    hints = typing.get_type_hints(cls)
    return {f.name: hints[f.name] for f in dataclasses.fields(cls)}


@functools.cache
def leaf_keys(cls: type = Config) -> tuple[str, ...]:
    """Every leaf key of `cls` as a dotted path (`latent.optim.lr`), in field order."""
    out: list[str] = []
    for name, tp in _fields(cls).items():
        out += [f"{name}.{k}" for k in leaf_keys(tp)] if _is_part(tp) else [name]
    return tuple(out)


def _suggestion(key: str) -> str | None:
    """The existing key closest to `key`, at any depth: the same leaf name in the same section first (`latent.lr`
    -> latent.optim.lr), then a leaf it starts, then a similar leaf name, then a similar whole key."""
    section, _, _ = key.partition(".")
    leaf = key.rpartition(".")[2]
    every = [k for k in leaf_keys() if "." in k]  # not `preset`
    pool = [k for k in every if k.partition(".")[0] == section] or every
    closeness = lambda k: difflib.SequenceMatcher(None, key, k).ratio()  # noqa: E731
    leaf_of = lambda k: k.rpartition(".")[2]  # noqa: E731
    for hits in (
        [k for k in pool if leaf_of(k) == leaf],
        [k for k in pool if leaf_of(k).startswith(leaf)],
        [k for k in pool if leaf_of(k) in difflib.get_close_matches(leaf, {leaf_of(k) for k in pool}, n=1)],
        difflib.get_close_matches(key, pool, n=1),
    ):
        if hits:
            return max(hits, key=closeness)
    return None


# Keys that left the schema, and where their job went (a command line or script of before gets the answer).
_MOVED = {
    "finetune.flow_steps": "eval.flow_steps (Euler steps at inference: the eval's, the server's) and "
    "finetune.val_flow_steps (the finetune validation's)",
}


def _unknown(key: str, level: str, cls: type) -> ConfigError:
    if key in _MOVED:
        return ConfigError(f"{key}: no longer a key; it became {_MOVED[key]}")
    best = _suggestion(key)
    hint = f" (did you mean {best}?)" if best else ""
    names = ", ".join(f"{n}.*" if _is_part(tp) else n for n, tp in _fields(cls).items() if n != "preset")
    return ConfigError(f"{key}: unknown key{hint}; {level or 'the config'} has {names}")


def key_type(key: str) -> Any:
    """The annotated type at a dotted key (a leaf's value type, or a part's class); refuses unknown keys."""
    cls, level = Config, ""
    parts = key.split(".")
    for i, name in enumerate(parts):
        fields = _fields(cls)
        if name not in fields or (not level and name == "preset"):
            raise _unknown(key, level, cls)
        tp, level = fields[name], f"{level}.{name}".lstrip(".")
        if i < len(parts) - 1 and not _is_part(tp):
            best = _suggestion(key)
            hint = f" (did you mean {best}?)" if best else ""
            raise ConfigError(f"{key}: unknown key{hint}; {level} is a value, not a part with fields")
        cls = tp
    return cls


# ---------------------------------------------------------------------------------------------- typed values


def _type_name(tp: Any) -> str:
    if typing.get_origin(tp) is Literal:
        return "one of " + ", ".join(repr(a) for a in typing.get_args(tp))
    if typing.get_origin(tp) is tuple:
        return f"tuple of {_type_name(typing.get_args(tp)[0])}"
    return getattr(tp, "__name__", str(tp))


def _coerce(key: str, tp: Any, value: Any) -> Any:
    """Convert `value` (a CLI string or a JSON value) to the annotated type `tp`, or refuse naming `key`."""
    origin = typing.get_origin(tp)
    bad = ConfigError(f"{key}: expected {_type_name(tp)}, got {value!r}")
    if origin is Literal:
        choices = typing.get_args(tp)
        if value in choices:
            return value
        raise bad
    if origin in (types.UnionType, typing.Union):
        for arm in typing.get_args(tp):
            if arm is type(None) and value in (None, "none", "None"):
                return None
        arms = [a for a in typing.get_args(tp) if a is not type(None)]
        return _coerce(key, arms[0], value)
    if origin is tuple:
        (item_tp, _ellipsis) = typing.get_args(tp)
        if isinstance(value, str):
            items = [v.strip() for v in value.split(",") if v.strip()]
        elif isinstance(value, Sequence):
            items = list(value)
        else:
            raise bad
        return tuple(_coerce(key, item_tp, v) for v in items)
    if tp is bool:
        if isinstance(value, bool):
            return value
        if isinstance(value, str) and value.lower() in ("true", "1", "yes"):
            return True
        if isinstance(value, str) and value.lower() in ("false", "0", "no"):
            return False
        raise bad
    if tp is int:
        if isinstance(value, bool):
            raise bad
        if isinstance(value, int):
            return value
        if isinstance(value, str):
            try:
                return int(value.replace("_", ""))
            except ValueError:
                raise bad from None
        raise bad
    if tp is float:
        if isinstance(value, bool):
            raise bad
        if isinstance(value, int | float):
            return float(value)
        if isinstance(value, str):
            try:
                return float(value)
            except ValueError:
                raise bad from None
        raise bad
    if tp is str:
        if isinstance(value, str):
            return value
        raise bad
    raise ConfigError(f"{key}: unsupported field type {tp!r}")


# ---------------------------------------------------------------------------------------------- bounds

# Every value is range-checked as it is set (presets, overrides, manifests), so an impossible value is refused with
# its key before any stage runs. By default an int lies in [0, 2**31) and a float is finite and >= 0; the tables
# below narrow that per leaf name (any section) and per whole key (which wins). A bound is (low, high, what):
# low <= value <= high; `_OPEN_LOW` and `_OPEN_HIGH` name the leaves whose end is open.
INT_MAX = 2**31 - 1
BATCH_MAX = 2**16  # examples per step or call: more is an allocation no machine here holds
_AT_LEAST_1 = (1, INT_MAX, "at least 1")
_BATCH = (1, BATCH_MAX, f"from 1 to {BATCH_MAX}")
_LEAF_BOUNDS: dict[str, tuple[float, float, str]] = {
    **dict.fromkeys(
        (  # noqa: SIM905  (58 names: as a list literal, one per line)
            "steps fsdp log_every checkpoint_every max_to_keep image_size horizon action_dim patch_size dim "
            "vit_depth vit_heads enc_depth dec_depth heads dim_head quant_dim code_grid channels downsample width "
            "depth kv_heads mlp_dim text_len latent_chunk action_chunk frame_stride holdout_every eval_windows "
            "episodes seeds execute_steps segment_steps flow_levels flow_warps flow_iters video_stride min_steps "
            "flow_steps res_blocks patch snapshot_steps widths blocks groups stem_stride keypoints feature_dim "
            "denoiser_width denoiser_blocks denoiser_kernel pixel_tokens pixel_widths pixel_blocks pixel_groups "
            "pixel_stem_stride pixel_keypoints"
        ).split(),
        _AT_LEAST_1,
    ),
    **dict.fromkeys(("batch_size", "label_batch", "token_batch", "num_envs"), _BATCH),
    "codebook_size": (2, INT_MAX, "at least 2"),
    "bpe_vocab": (4, INT_MAX, "at least 4 (3 special tokens and one more)"),
    "bins": (2, INT_MAX, "at least 2"),
    "frames": (2, INT_MAX, "at least 2 (a clip has transitions)"),
    "jpeg_quality": (1, 100, "from 1 to 100"),
    "lr": (0.0, math.inf, "greater than 0"),
    "berhu_threshold": (0.0, math.inf, "greater than 0"),
    "b1": (0.0, 1.0, "in [0, 1)"),
    "b2": (0.0, 1.0, "in [0, 1)"),
    "dropout": (0.0, 1.0, "in [0, 1)"),
    "sigma_min": (0.0, 1.0, "in [0, 1)"),
    "discard_threshold": (0.0, 1.0, "in [0, 1]"),
    "max_static_agreement": (0.0, 1.0, "in [0, 1]"),
    "fps": (0.0, math.inf, "greater than 0"),
    "rope_theta": (0.0, math.inf, "greater than 0"),
    "norm_eps": (0.0, math.inf, "greater than 0"),
    "time_beta_a": (0.0, math.inf, "greater than 0"),
    "time_beta_b": (0.0, math.inf, "greater than 0"),
}
_KEY_BOUNDS: dict[str, tuple[float, float, str]] = {
    "eval.flow_steps": (0, INT_MAX, "0 (the policy's own) or more"),
    "finetune.val_flow_steps": _AT_LEAST_1,
    "eval.reach_distance": (0.0, math.inf, "greater than 0"),
    "eval.lift_height": (0.0, math.inf, "greater than 0"),
    "collect.max_steps": (1, INT_MAX, "from 1 to 2**31 - 1"),  # eval.max_steps 0 means SIMPLER's lengths
    "collect.demo_episodes": _AT_LEAST_1,
    "latent.action_demos": (0.0, 1.0, "a fraction in (0, 1] of the demos' training episodes"),
    "latent.action_batch_size": _BATCH,
}
_OPEN_HIGH = {"b1", "b2", "dropout", "sigma_min"}  # high end excluded
_OPEN_LOW = {
    "lr",
    "action_demos",
    "berhu_threshold",
    "fps",
    "rope_theta",
    "norm_eps",
    "time_beta_a",
    "time_beta_b",
    "reach_distance",
    "lift_height",
}
_MEMBERS: dict[str, tuple[str, ...]] = {
    "collect.tasks": SIMPLER_TASKS,
    "eval.tasks": SIMPLER_TASKS,
    "eval.variants": EVAL_VARIANTS,
}


def _bound(key: str) -> tuple[float, float, str] | None:
    return _KEY_BOUNDS.get(key) or _LEAF_BOUNDS.get(key.rpartition(".")[2])


def check_value(key: str, value: Any) -> None:
    """Refuse a value outside its key's range (see the tables above), naming the key, the range and the value."""
    leaf = key.rpartition(".")[2]
    if key in _MEMBERS:
        bad = [v for v in value if v not in _MEMBERS[key]]
        if bad or not value:
            what = f"{bad[0]!r}" if bad else "an empty list"
            raise ConfigError(f"{key}: {what}; expected some of {', '.join(_MEMBERS[key])}")
        if len(set(value)) != len(value):
            raise ConfigError(f"{key}: {list(value)} names one twice")
        return
    if isinstance(value, tuple):
        for v in value:
            check_value(key, v)
        if leaf == "mix_weights" and value and sum(value) <= 0:
            raise ConfigError(f"{key}: {list(value)}; expected weights with a positive sum")
        if leaf == "levels" and any(v < 2 for v in value):
            raise ConfigError(f"{key}: {list(value)}; expected FSQ levels of at least 2")
        return
    if isinstance(value, bool) or not isinstance(value, int | float):
        return
    if isinstance(value, float) and not math.isfinite(value):
        raise ConfigError(f"{key}: {value!r}; expected a finite number")
    lo, hi, what = _bound(key) or (
        (0, INT_MAX, "from 0 to 2**31 - 1") if isinstance(value, int) else (0.0, math.inf, "at least 0")
    )
    low_ok = value > lo if leaf in _OPEN_LOW else value >= lo
    high_ok = value < hi if leaf in _OPEN_HIGH else value <= hi
    if not (low_ok and high_ok):
        raise ConfigError(f"{key}: {value!r}; expected {what}")


def _replace(obj: Any, updates: Mapping[str, Any]) -> Any:
    """`obj` with `updates` applied: a name maps to a new value, or to a mapping of updates of that part."""
    return dataclasses.replace(
        obj, **{k: _replace(getattr(obj, k), v) if isinstance(v, dict) else v for k, v in updates.items()}
    )


def override(cfg: Config, overrides: Mapping[str, Any]) -> Config:
    """Return `cfg` with dotted-key overrides applied at any depth (`{"latent.optim.lr": "3e-4"}`); refuses unknown
    keys (naming the closest one) and keys of a whole part (`latent.model`)."""
    updates: dict[str, Any] = {}
    for key, raw in overrides.items():
        tp = key_type(key)
        if _is_part(tp):
            raise ConfigError(f"{key}: expected a dotted key like {key}.<field> (one of {', '.join(_fields(tp))})")
        *path, name = key.split(".")
        node = updates
        for p in path:
            node = node.setdefault(p, {})
        node[name] = _coerce(key, tp, raw)
        check_value(key, node[name])
    return _replace(cfg, updates)


def to_dict(obj: Any, *, runtime: bool = True) -> dict[str, Any]:
    """A JSON-ready dict of a config or a part of one (tuples become lists); `runtime=False` leaves out every
    `Runtime` part."""
    out = {}
    for f in dataclasses.fields(obj):
        v = getattr(obj, f.name)
        if isinstance(v, Runtime) and not runtime:
            continue
        out[f.name] = to_dict(v, runtime=runtime) if dataclasses.is_dataclass(v) else _json_value(v)
    return out


def _json_value(v: Any) -> Any:
    return list(v) if isinstance(v, tuple) else v


def hashed(cfg: Config, paths: Sequence[str], exclude: Sequence[str] = ()) -> dict[str, Any]:
    """What an artifact id covers of `cfg`: the parts at `paths` (a section, or a dotted part or field of one) less
    the keys in `exclude`, as nested dicts without their `runtime` parts. `hashed(cfg, ["data.horizon",
    "latent.model.code_grid"])` is `{"data": {"horizon": 14}, "latent": {"model": {"code_grid": 2}}}`."""
    out: dict[str, Any] = {}
    for path in paths:
        value: Any = cfg
        for name in path.split("."):
            value = getattr(value, name)
        *parents, name = path.split(".")
        node = out
        for p in parents:
            node = node.setdefault(p, {})
        node[name] = to_dict(value, runtime=False) if dataclasses.is_dataclass(value) else _json_value(value)
    for path in (*exclude, *_switched_off(cfg)):
        *parents, name = path.split(".")
        node = out
        for p in parents:
            node = node.get(p, {})
        node.pop(name, None)
    return out


# Options added after artifacts were built without them: (switch key, its "off" value, the prefix of the option's
# fields beside it). While the switch is off, the switch and those fields stay out of every id, so a config that
# never sets them has the id it had before the option existed.
_OFF_SWITCHES: tuple[tuple[str, Any, str], ...] = (
    ("finetune.model.pixel_encoder", "none", "pixel_"),
    ("latent.action_weight", 0.0, "action_"),
)


def _switched_off(cfg: Config) -> list[str]:
    """The keys `_OFF_SWITCHES` leaves out of `cfg`'s ids."""
    keys = []
    for switch, off, prefix in _OFF_SWITCHES:
        part, _, name = switch.rpartition(".")
        node: Any = cfg
        for p in part.split("."):
            node = getattr(node, p)
        if getattr(node, name) == off:
            keys += [f"{part}.{f.name}" for f in dataclasses.fields(node) if f.name.startswith(prefix)]
    return keys


def _flatten(d: Mapping[str, Any], prefix: str = "") -> dict[str, Any]:
    """Nested dicts of parts as dotted leaf keys, each key checked against the schema on the way."""
    out = {}
    for k, v in d.items():
        key = f"{prefix}{k}"
        tp = key_type(key)
        if _is_part(tp) and not isinstance(v, Mapping):
            raise ConfigError(f"{key}: expected a mapping of fields, got {v!r}")
        if isinstance(v, Mapping) and not _is_part(tp):
            raise ConfigError(f"{key}: expected {_type_name(tp)}, got {v!r}")
        out.update(_flatten(v, f"{key}.") if isinstance(v, Mapping) else {key: v})
    return out


def from_dict(d: Mapping[str, Any]) -> Config:
    """Rebuild a Config from `to_dict` or `hashed` output (a manifest's config), on its preset (default tiny): the
    keys it holds are set, the others keep the preset's values; unknown or mistyped keys are refused."""
    d = dict(d)
    base = preset(d.pop("preset", "tiny"))
    return override(base, _flatten(d))


def parse_args(argv: Sequence[str], default_preset: str = "tiny") -> tuple[Config, list[str]]:
    """Parse `--preset NAME` and `--section.key VALUE` / `--section.part.key=VALUE`; return (config, other args).

    The preset is applied first wherever it appears, then overrides in order. Arguments that are not config
    keys (no dot after `--`) are returned untouched for the caller's own parser.
    """
    name = default_preset
    pairs: list[tuple[str, str]] = []
    rest: list[str] = []
    args = list(argv)
    i = 0
    while i < len(args):
        arg = args[i]
        key, eq, val = arg[2:].partition("=") if arg.startswith("--") else ("", "", "")
        if key == "preset" or "." in key:
            if not eq:
                if i + 1 >= len(args):
                    raise ConfigError(f"{key}: missing value")
                val = args[i + 1]
                i += 1
            if key == "preset":
                name = val
            else:
                pairs.append((key, val))
        else:
            rest.append(arg)
        i += 1
    cfg = preset(name)
    for key, val in pairs:  # one at a time so a repeated key takes the last value
        cfg = override(cfg, {key: val})
    return cfg, rest
