"""Configs as code, the schema: one frozen dataclass per pipeline stage, nested `model` / `optim` / `run` /
`runtime` parts, and what an artifact id covers of them (`hashed`). The presets (`tiny`, `cpu`, `small`, `paper`)
are in `vipra_jax.presets`; reading values into a config (dotted overrides, manifests, the command line, per-key
help) is `vipra_jax.config_cli`.

A `Config` holds one section per stage (docs/stages.md, "Configs"). A training section (`latent`, `tokenizer`,
`pretrain`, `finetune`) holds
- `model`: the architecture, the fields its model's shape is built from (`vipra_jax.loaders`: `lam`, `tokenizer`,
  `video_model`, `policy`); the LAM's, the tokenizer's and the action head's parts are declared in
  `vipra_jax.architecture` and are the bases of their shapes, so an architecture field is declared once;
- `optim`: the optimiser (one `OptimConfig` type for every section);
- `run`: what the run computes besides them: steps, batch size, device layout, log rows;
- `runtime`: how the run is carried out, never what it computes (checkpoint cadence, streaming, prefetch). It is left
  out of artifact ids (`hashed`), so e.g. `--latent.runtime.stream true` reuses the in-memory artifact.
A stage's artifact id covers only the parts it declares, so changing `finetune.optim.lr` never invalidates a
`latent` artifact. A field's range is its annotation (`lr: Positive`, `batch_size: Batch`: `vipra_jax.fields`);
without one an int lies in [0, 2**31) and a float is finite and >= 0. Every value is checked as it is set
(presets, overrides, manifests), so an impossible value is refused with its key before any stage runs."""

from __future__ import annotations

import dataclasses
import functools
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Annotated, Any, Literal

from vipra_jax.architecture import (
    ActionModelConfig,
    LatentModelConfig,
    TokenizerModelConfig,
    TransformerModelConfig,
    VisuomotorModelConfig,
)
from vipra_jax.fields import (
    INT_MAX,
    AtLeast1,
    Batch,
    Bounds,
    Check,
    ConfigError,
    Counts,
    Fraction,
    Members,
    Positive,
    Share,
    hints,
)
from vipra_jax.registry.tasks import task_names

SIMPLER_TASKS = task_names()  # the task registry's (vipra_jax/registry/tasks.py), in its order
EVAL_VARIANTS = ("grid", "random", "held_out")  # vipra_jax.envs.tasks.VARIANTS (tests/test_config.py checks)

Tasks = Annotated[tuple[str, ...], Members(SIMPLER_TASKS)]
Variants = Annotated[tuple[str, ...], Members(EVAL_VARIANTS)]
JpegQuality = Annotated[int, Bounds(1, 100, "from 1 to 100")]
StepCap = Annotated[int, Bounds(1, INT_MAX, "from 1 to 2**31 - 1")]  # eval.max_steps 0 means SIMPLER's lengths
TrainSeed = Annotated[int, Bounds(-1, INT_MAX, "-1 (the chain's --seed) or from 0 to 2**31 - 1")]
ClipFrames = Annotated[int, Bounds(2, INT_MAX, "at least 2 (a clip has transitions)")]
EulerSteps = Annotated[int, Bounds(0, INT_MAX, "0 (the policy's own) or more")]
BpeVocab = Annotated[int, Bounds(4, INT_MAX, "at least 4 (3 special tokens and one more)")]
# sampling weights: each at least 0, and some weight somewhere (an empty tuple: no mixture)
Weights = Annotated[tuple[float, ...], Check(lambda w: not w or sum(w) > 0, "weights with a positive sum")]


# ---------------------------------------------------------------------------------------------- shared parts


@dataclass(frozen=True)
class OptimConfig:
    """AdamW with global-norm clipping and a linear warm-up (`vipra_jax.train.optim.build_optimizer`)."""

    lr: Positive = 1e-3
    warmup_steps: int = 0
    weight_decay: float = 0.0
    max_grad_norm: float = 1.0  # 0: no clipping
    b1: Fraction = 0.9
    b2: Fraction = 0.999


@dataclass(frozen=True)
class RunConfig:
    """A training run's length, batch and device layout, and its log rows."""

    steps: AtLeast1 = 30
    batch_size: Batch = 8
    fsdp: AtLeast1 = 1  # devices per parameter shard (mesh ('data', 'fsdp') over every local device)
    # rows of `metrics.jsonl`, which is part of the payload (and the last row is the manifest's train metrics)
    log_every: AtLeast1 = 5
    # parameter snapshots kept at these optimiser steps (increasing, below `steps`; the final weights are the
    # artifact's own): `vipra_jax.train.snapshots`; finetune stores them as `snapshots/step_NNNNN/params.npz`
    snapshot_steps: Counts = ()


@dataclass(frozen=True)
class Runtime:
    """Base of every `runtime` part: how a build is carried out, never what it computes; left out of artifact ids.

    A field belongs here only if no value of it changes a payload byte. Inference batch sizes do not qualify:
    batched matmuls and convolutions round differently at another batch size (the LAM's latents move by ulps),
    so `latent.label_batch` and `tokenizer.token_batch` stay in the id."""


@dataclass(frozen=True)
class TrainRuntime(Runtime):
    """Checkpointing of a training run (a killed run resumes bit for bit from any checkpoint)."""

    checkpoint_every: AtLeast1 = 10
    max_to_keep: AtLeast1 = 2


@dataclass(frozen=True)
class CorpusRuntime(TrainRuntime):
    """A training run over episode files: in memory or streamed (the same batches either way), prefetched."""

    stream: bool = False  # read from the episode files on demand instead of loading the corpus into memory
    prefetch: int = 2  # batches prepared on a thread ahead of the training step (0: none)


@dataclass(frozen=True)
class IngestRuntime(Runtime):
    prefetch: int = 4  # episodes decoded ahead of the writer (bounded: memory holds at most this many)


# ---------------------------------------------------------------------------------------------- model parts
# `latent.model`, `tokenizer.model` and `finetune.model` are declared in vipra_jax/architecture.py, where the
# models' shapes are derived from them; the video model's part is here (its shape is built from more than it).


@dataclass(frozen=True)
class VideoModelConfig(TransformerModelConfig):
    """The video model's architecture: the decoder's fields (`TransformerModelConfig`, vipra_jax/architecture.py:
    `TransformerShape` is exactly those), the `VideoModelShape` fields that are not vocabulary sizes (those come
    from the input artifacts), and the BPE vocabulary to train (text_encoder=bpe)."""

    text_encoder: Literal["minilm", "bpe"] = "minilm"
    text_len: AtLeast1 = 16  # text positions (padded/truncated)
    bpe_vocab: BpeVocab = 384  # BPE vocabulary trained on the instructions (text_encoder=bpe)
    latent_chunk: AtLeast1 = 14  # latent transitions in the chunk (1: the -AC ablation); <= data.horizon
    future_frame: bool = True  # False: the -SP2 ablation (no future frame tokens, no latent-state loss)
    latent_actions: bool = True  # False: the -LA ablation (no latent action tokens, no latent-action loss)
    # Pixel tokens in pretraining (docs/differences.md, "The policy's pixel tokens"): "resnet" puts `pixel_tokens`
    # tokens of frames t-1, t's pixels (models/pixel_encoder.py, `finetune.model.pixel_encoder`'s encoder) after
    # frame t's image tokens, where the policy puts them, so a policy with the same layout starts from pretrained
    # pixel weights; inputs only, no loss on them. The `pixel_*` fields mirror `finetune.model`'s; while this is
    # "none" none of them enters an artifact id (`_OFF_SWITCHES`).
    pixel_encoder: Literal["none", "resnet"] = "none"
    pixel_tokens: AtLeast1 = 4
    pixel_widths: Counts = (8, 16)
    pixel_blocks: AtLeast1 = 1
    pixel_groups: AtLeast1 = 4
    pixel_stem_stride: AtLeast1 = 1
    pixel_keypoints: AtLeast1 = 16


def _optim(**kw: Any) -> Any:
    return field(default_factory=functools.partial(OptimConfig, **kw))


def _run(**kw: Any) -> Any:
    return field(default_factory=functools.partial(RunConfig, **kw))


def _part(cls: type) -> Any:
    return field(default_factory=cls)


@dataclass(frozen=True)
class VisuomotorConfig(VisuomotorModelConfig):
    """The calibrating baseline (`finetune.init visuomotor`, docs/baseline.md): raw pixels through a GroupNorm ResNet,
    the instruction pooled, optionally the proprio vector, and a FiLM 1D-conv flow-matching head over the chunk
    (`vipra_jax.models.visuomotor_head`). Its architecture fields are `VisuomotorModelConfig`'s
    (vipra_jax/architecture.py); its flow settings, chunk, demos and validation windows are the `finetune` section's,
    as ViPRA-FM's; its optimiser and run are its own."""

    proprio: bool = False  # read the 8-D proprio (TCP xyz, quaternion, gripper); ViPRA's policies never do
    bpe_vocab: BpeVocab = 384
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

    image_size: AtLeast1 = 64  # square frames, pixels
    camera: str = "3rd_view"
    fps: Positive = 5.0  # SIMPLER Bridge control rate
    horizon: AtLeast1 = 14  # H: future frame t+H and action chunk t..t+H-1
    action_dim: AtLeast1 = 7  # dx dy dz droll dpitch dyaw gripper
    # How episodes store frames: png is lossless, so training sees the pixels the closed loop renders; jpeg
    # (at jpeg_quality) is smaller but moves 64 px renders' pixels by up to 145/255 and flips ~8 % of image tokens.
    frame_format: Literal["png", "jpeg"] = "png"
    jpeg_quality: JpegQuality = 90


@dataclass(frozen=True)
class CollectConfig:
    """Data collection in the MJX WidowX suite (randomised variant; the held-out variant is never collected)."""

    tasks: Tasks = SIMPLER_TASKS
    video_episodes_per_task: int = 1  # actionless: the robot solving the task (scripted expert)
    hand_episodes_per_task: int = 1  # actionless: a second embodiment, a floating two-finger hand, solving it
    play_episodes: int = 2  # actionless: the robot moving at random (smooth play)
    demo_episodes: AtLeast1 = 4  # with actions, tasks in turn: the finetuning demonstrations
    val_demo_episodes: int = 2  # more demos, for validation only: finetuning's held-out chunk MSE is scored on them
    max_steps: StepCap = 20  # control steps per recorded episode (SIMPLER evaluates 60, eggplant 120)
    num_envs: Batch = 8  # worlds per batched rollout
    noise: float = 1.0  # scale of the expert's speed/waypoint/pause variation


@dataclass(frozen=True)
class LatentConfig:
    """Latent action model (LAQ): ViT + ST-transformer IDM encoder, NSVQ, causal FiLM decoder (docs/sources.md §1)."""

    model: LatentModelConfig = _part(LatentModelConfig)
    optim: OptimConfig = _optim(max_grad_norm=6.0)
    run: RunConfig = _run(batch_size=8)
    runtime: CorpusRuntime = _part(CorpusRuntime)
    frames: ClipFrames = 4  # frames per training clip (official 8)
    frame_stride: AtLeast1 = 1  # steps between clip frames (official: SSv2 2, robot data 1)
    # Sampling weights of the `videos`, `videos_2`, `videos_3` inputs (a weighted corpus, e.g. robot + human
    # clips); empty: one source, or every clip of every source equally likely.
    mix_weights: Weights = ()
    discard_threshold: Share = 0.015
    max_codebook_update_step: int = 120_000  # the official replacement schedule is scaled to end here
    # Where a dead code restarts: "copy" of a used code (official), or "latent": a continuous latent of the current
    # batch (docs/latent_collapse.md: the official copies are exact float32 duplicates and revive nothing).
    code_restart: Literal["copy", "latent"] = "latent"
    holdout_every: AtLeast1 = 10  # every n-th video episode is held out of training; code statistics are measured on it
    # Quality gate on the held-out code statistics: a codebook below this perplexity, or with a code unused, has
    # collapsed; on_collapse says whether the stage warns (the artifact is still built) or refuses.
    min_perplexity: float = 4.0
    # ... or whose codes ignore the motion: this share or more of the held-out codes equal those of the same clips
    # held still (the `cpu` LAM that fooled the perplexity gate: 0.987; a random-init LAM: 0.91)
    max_static_agreement: Share = 0.8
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
    berhu_threshold: Positive = 0.05
    lpips_weight: float = 0.5
    lpips_net: Literal["alex", "vgg"] = "alex"
    flow_weight: float = 0.1  # 0 switches the flow-consistency term off (the ablation)
    flow_kickin_step: int = 60_000
    flow_warmup_steps: int = 10_000
    flow_method: Literal["horn_schunck", "lucas_kanade"] = "horn_schunck"
    flow_levels: AtLeast1 = 3
    flow_warps: AtLeast1 = 3
    flow_iters: AtLeast1 = 30
    pretrained_encoder: str = ""  # a DINOv2 checkpoint (.safetensors/.npz, DINOv2 key layout) for the per-frame ViT
    pretrained_lr_mult: float = 0.1  # learning-rate multiplier of a pretrained encoder (official)
    label_batch: Batch = 16  # windows per labelling call
    # LAOM-style action supervision (docs/latent_actions.md, "A little action supervision"): with `action_weight`
    # > 0 the stage takes the optional `demos` input, and every step adds `action_batch_size` clips of the first
    # `action_demos` (a fraction) of its training episodes, seeded, to the batch: they go through the same LAM loss,
    # plus `action_weight` times the MSE of a head (linear, or one hidden layer of `action_hidden` units) from each
    # transition's continuous latent to its normalised action (for a frame stride k, the sum of the k actions
    # between the two frames, the gripper the last command). While the weight is 0 these keys stay out of ids.
    action_weight: float = 0.0
    action_demos: Annotated[
        float, Bounds(0.0, 1.0, "a fraction in (0, 1] of the demos' training episodes", open_low=True)
    ] = 1.0
    action_batch_size: Batch = 4
    action_hidden: int = 0


@dataclass(frozen=True)
class TokenizerConfig:
    """Image tokenizer trained in-project: conv autoencoder + FSQ (frames -> grid of discrete tokens)."""

    model: TokenizerModelConfig = _part(TokenizerModelConfig)
    optim: OptimConfig = _optim(max_grad_norm=1.0)
    run: RunConfig = _run(batch_size=16)  # frames per step
    runtime: CorpusRuntime = _part(CorpusRuntime)
    lpips_weight: float = 0.0  # perceptual term (AlexNet-LPIPS) on top of L1
    holdout_every: AtLeast1 = 10  # every n-th episode is held out of training; PSNR and code usage are measured on them
    token_batch: Batch = 64  # frames per tokenizing call (also the held-out evaluation's)


@dataclass(frozen=True)
class PretrainConfig:
    """LLaMA-style model over [text][frame t-1][frame t][frame t+H][latent chunk] (docs/sources.md §2)."""

    model: VideoModelConfig = _part(VideoModelConfig)
    optim: OptimConfig = _optim(max_grad_norm=1.0)
    run: RunConfig = _run(batch_size=8)
    runtime: TrainRuntime = _part(TrainRuntime)
    # Sampling weights of the (`videos`, `labels`, `image_tokens`) and (`videos_2`, `labels_2`, `image_tokens_2`)
    # inputs; empty: one source, or every window of both equally likely.
    mix_weights: Weights = ()
    latent_action_weight: float = 0.48
    latent_state_weight: float = 0.48
    text_weight: float = 0.02  # BPE text CE; MiniLM features are inputs only, so it has no text loss
    init_from: str = ""  # a Hugging Face LLaMA checkpoint (safetensors, optionally sharded) for the decoder
    holdout_every: AtLeast1 = 10  # every n-th episode is held out; validation losses are measured on them
    eval_windows: AtLeast1 = 64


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
    val_flow_steps: AtLeast1 = 10
    # start from the pretrain artifact's snapshot at this step (pretrain.run.snapshot_steps); 0: its final weights.
    # The pretraining budget curve: one pretrain run, a finetune from each snapshot
    pretrain_step: int = 0
    time_beta_a: Positive = 1.5  # B ~ Beta(a, b), t = (1 - sigma_min)(1 - B); x_t = (1 - (1 - sigma) t) eps + t a
    time_beta_b: Positive = 1.0
    sigma_min: Fraction = 0.001
    # augmentation of the training frames before tokenising (what and how it is drawn: the three keys below);
    # never at eval
    augment: bool = False
    # which images share an augmentation draw: "each" on its own (the official loader: frames t-1 and t get two
    # crops, so their difference is no longer the motion), "together" one draw for a sample's frames t-1, t and
    # future frame (as the visuomotor baseline's shift). Read only with augment true
    augment_frames: Literal["each", "together"] = "each"
    # what the augmentation is: "official" (crop-resize + colour jitter, the official img_aug) or "shift" (pad by
    # augment_shift_pad px, border repeated, crop back at a random integer offset: the visuomotor baseline's)
    augment_style: Literal["official", "shift"] = "official"
    augment_shift_pad: int = 4
    # whether the image tokens are the augmented frames' (true: the official loader's, tokenised by the frozen
    # tokenizer in the step) or the un-augmented frames' tokens, the ones validation and the loop read (false: the
    # augmentation reaches only the pixel encoder's frames, so it needs finetune.model.pixel_encoder). The preset's
    # augmentation changes ~80 % of a frame's tokens (benchmarks/RESULTS.md, "Augmented frames' tokens...")
    augment_tokens: bool = True
    eval_windows: AtLeast1 = 32  # windows of the validation demos whose sampled chunks are scored
    # the training's own seed (initialisation, batch order, dropout, flow-matching draws); -1: the chain's --seed.
    # Another value trains the same policy again on the same upstream artifacts: the spread over training seeds of
    # one data draw. Validation keeps the chain's seed (the same windows and draws), so val metrics compare across it
    train_seed: TrainSeed = -1
    visuomotor: VisuomotorConfig = _part(VisuomotorConfig)  # read by `finetune_visuomotor` only


@dataclass(frozen=True)
class EvalConfig:
    """Closed-loop evaluation on the four SIMPLER Bridge tasks (`evals/closed_loop.py`), on device, batched."""

    tasks: Tasks = SIMPLER_TASKS
    variants: Variants = ("grid",)  # grid (SIMPLER's 24 layouts), random (training look), held_out
    episodes: AtLeast1 = 2  # per task and variant (grid ids cycle 0..23; SIMPLER: 24)
    seeds: AtLeast1 = 1  # k: every episode is run k times with another policy seed (and another draw off the grid)
    max_steps: int = 30  # episode length cap; 0: SIMPLER's (60, eggplant 120). Tiny demos last 20 steps
    # actions executed per chunk before replanning (14: open loop); <= finetune.model.action_chunk
    execute_steps: AtLeast1 = 7
    num_envs: Batch = 8  # episodes simulated at once
    segment_steps: AtLeast1 = 30  # control steps per compiled call (SIMPLER's episodes last 60, eggplant 120)
    record_per_batch: int = 8  # episodes per batch whose frames are kept (montage candidates)
    montage_episodes: int = 8  # successes and failures in `montage.mp4`
    smoothness_episodes: int = 16  # executed action sequences kept in `actions.npz` for the smoothness figure
    # Eval-time knobs, never retraining (`vipra_jax.loaders.policy.load_policy`; the eval's choice wins):
    snapshot_step: int = 0  # the finetune snapshot to evaluate (one of finetune.run.snapshot_steps); 0: the final
    # FM Euler steps at sampling; 0: the policy's own, the steps its validation used (`finetune.val_flow_steps`;
    # `finetune.flow_steps` in the manifest of a policy built before that field was renamed)
    flow_steps: EulerSteps = 0
    noise: float = 1.0  # FM initial-noise scale: 1 samples, 0 integrates from zero noise (the mean action)
    # The funnel (`vipra_jax.envs.metrics.funnel_step`): reached = TCP within `reach_distance` m of the source's
    # centre of mass; lifted = grasped with the source `lift_height` m above where it settled
    reach_distance: Positive = 0.03
    lift_height: Positive = 0.02
    # at each replan, ask the scripted expert for its action in the reached state and score the executed first
    # action against it (`evals.closed_loop.ExpertQuery`); costs one expert step per replan
    expert_actions: bool = False


@dataclass(frozen=True)
class SimConfig:
    """The engine that steps the Bridge physics in `collect` and `eval` (both read this section)."""

    # mjx: MJX, jitted with the rest (GPU); native: MuJoCo C on CPU threads between jitted JAX halves, for machines
    # without a GPU (`vipra_jax/envs/native.py`); warp: MuJoCo Warp's kernels inside the same jit as mjx (CPU or CUDA
    # GPU; needs warp-lang: `vipra_jax/envs/warp.py`). The same tasks, controller and metrics; trajectories differ by
    # float32-vs-float64 and collider details (benchmarks/RESULTS.md, "Native physics"; docs/simulation.md).
    backend: Literal["mjx", "native", "warp"] = "mjx"
    threads: int = 0  # native: worker threads, 0 = every CPU core; results are bit-identical at any count


@dataclass(frozen=True)
class IngestConfig:
    """Bringing outside data in: LeRobot datasets and folders of video clips -> MCAP episodes (`vipra ingest`)."""

    camera: str = ""  # LeRobot image/video feature; "" = the first one in info.json
    action_key: str = "action"
    state_key: str = "observation.state"  # "" = no proprio
    actions: Literal["delta", "absolute"] = "delta"  # how actions are resampled: summed over a step, or picked
    keep_actions: bool = True  # False: an actionless `videos` artifact even from a dataset with actions
    video_stride: AtLeast1 = 2  # raw video folders: keep every n-th frame (official SSv2: 2)
    use_template: bool = False  # SSv2: the instruction is the template ("Pushing [something]") not the label
    embodiment: str = ""  # stored in each episode's metadata; "" = "lerobot" / "human"
    min_steps: AtLeast1 = 15  # episodes shorter than this after resampling (a window: H + 1) are skipped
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


def is_part(tp: Any) -> bool:
    """A nested config class (a section or a part of one), as opposed to a value type."""
    return isinstance(tp, type) and dataclasses.is_dataclass(tp)


def field_types(cls: type) -> dict[str, Any]:
    """A part's fields and their annotated types (bounds included: `vipra_jax.fields`), in field order."""
    return hints(cls)


@functools.cache
def leaf_keys(cls: type = Config) -> tuple[str, ...]:
    """Every leaf key of `cls` as a dotted path (`latent.optim.lr`), in field order."""
    out: list[str] = []
    for name, tp in field_types(cls).items():
        out += [f"{name}.{k}" for k in leaf_keys(tp)] if is_part(tp) else [name]
    return tuple(out)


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
    ("pretrain.model.pixel_encoder", "none", "pixel_"),
    ("latent.action_weight", 0.0, "action_"),
    ("finetune.model.image_tokens", "read", "image_tokens"),
    ("finetune.augment_tokens", True, "augment_tokens"),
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


def __getattr__(name: str) -> Any:
    """`override`, `from_dict`, `parse_args` and `key_type` live in `vipra_jax.config_cli` (reading values against
    this schema); they stay reachable as `config.override` etc. for the code and tests that call them so."""
    if name in ("override", "from_dict", "parse_args", "key_type"):
        from vipra_jax import config_cli  # noqa: PLC0415  (it imports this module)

        return getattr(config_cli, name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
