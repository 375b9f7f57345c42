"""Configs as code: one frozen dataclass per pipeline stage, named presets, typed overrides.

A `Config` holds one section per stage (docs/stages.md, "Configs"). A stage's artifact id covers only the sections
it declares, so changing `finetune.lr` never invalidates a `latent` artifact. Overrides are dotted keys
(`latent.lr=3e-4`), parsed against the field's annotated type; unknown keys and values of the wrong type are refused
with the key's name. The `paper` preset carries the official code's published hyperparameters (docs/sources.md §1).
"""

from __future__ import annotations

import dataclasses
import difflib
import types
import typing
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any, Literal

SIMPLER_TASKS = ("spoon_on_towel", "carrot_on_plate", "stack_cube", "eggplant_in_basket")


class ConfigError(ValueError):
    """A config key or value that cannot be accepted; the message names the key."""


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

    frames: int = 4  # frames per training clip (official 8)
    frame_stride: int = 1  # steps between clip frames (official: SSv2 2, robot data 1)
    # Sampling weights of the `videos`, `videos_2`, `videos_3` inputs (a weighted corpus, e.g. robot + human
    # clips); empty: one source, or every clip of every source equally likely.
    mix_weights: tuple[float, ...] = ()
    stream: bool = False  # read clips from the episode files on demand instead of loading the corpus into memory
    prefetch: int = 2  # batches prepared on a thread ahead of the training step (0: none)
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
    discard_threshold: float = 0.015
    max_codebook_update_step: int = 120_000  # the official replacement schedule is scaled to end here
    # Where a dead code restarts: "copy" of a used code (official), or "latent": a continuous latent of the current
    # batch (docs/latent_collapse.md: the official copies are exact float32 duplicates and revive nothing).
    code_restart: Literal["copy", "latent"] = "latent"
    holdout_every: int = 10  # every n-th video episode is held out of training; code statistics are measured on it
    # Quality gate on the held-out code statistics: a codebook below this perplexity, or with a code unused, has
    # collapsed; on_collapse says whether the stage warns (the artifact is still built) or refuses.
    min_perplexity: float = 4.0
    on_collapse: Literal["warn", "refuse"] = "warn"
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
    lr: float = 1e-3
    warmup_steps: int = 0
    weight_decay: float = 0.0
    max_grad_norm: float = 6.0
    batch_size: int = 8
    steps: int = 30
    fsdp: int = 1  # devices per parameter shard (mesh ('data', 'fsdp') over every local device)
    log_every: int = 5
    checkpoint_every: int = 10
    max_to_keep: int = 2
    label_batch: int = 16  # windows per labelling call


@dataclass(frozen=True)
class TokenizerConfig:
    """Image tokenizer trained in-project: conv autoencoder + FSQ (frames -> grid of discrete tokens)."""

    levels: tuple[int, ...] = (4, 4, 4)  # FSQ levels per latent channel; codebook size = their product
    channels: int = 32
    downsample: int = 8  # image_size / downsample tokens per side (a power of 2)
    res_blocks: int = 1
    patch: int = 1  # pixels folded into channels per side before the first conv: patch 2 makes a CPU step ~6x cheaper
    lpips_weight: float = 0.0  # perceptual term (AlexNet-LPIPS) on top of L1
    lr: float = 1e-3
    warmup_steps: int = 0
    weight_decay: float = 0.0
    max_grad_norm: float = 1.0
    batch_size: int = 16  # frames per step
    steps: int = 30
    holdout_every: int = 10  # every n-th episode is held out of training; PSNR and code usage are measured on them
    stream: bool = False  # read frames from the episode files on demand instead of loading the corpus into memory
    prefetch: int = 2  # batches prepared on a thread ahead of the training step (0: none)
    log_every: int = 5
    checkpoint_every: int = 10
    max_to_keep: int = 2
    token_batch: int = 64  # frames per tokenizing call


@dataclass(frozen=True)
class PretrainConfig:
    """LLaMA-style model over [text][frame t-1][frame t][frame t+H][latent chunk] (docs/sources.md §2)."""

    width: int = 64
    depth: int = 2
    heads: int = 4
    kv_heads: int = 4  # < heads: grouped-query attention
    mlp_dim: int = 128
    rope_theta: float = 10_000.0
    dtype: Literal["float32", "bfloat16"] = "float32"  # compute dtype (bf16 on GPU); parameters stay f32
    scan_layers: bool = True
    remat: Literal["none", "full", "dots"] = "none"
    text_encoder: Literal["minilm", "bpe"] = "minilm"
    text_len: int = 16  # text positions (padded/truncated)
    bpe_vocab: int = 384  # BPE vocabulary trained on the instructions (text_encoder=bpe)
    future_frame: bool = True  # False: the -SP2 ablation (no future frame tokens, no latent-state loss)
    latent_actions: bool = True  # False: the -LA ablation (no latent action tokens, no latent-action loss)
    latent_chunk: int = 14  # latent transitions in the chunk (1: the -AC ablation); <= data.horizon
    # Sampling weights of the (`videos`, `labels`, `image_tokens`) and (`videos_2`, `labels_2`, `image_tokens_2`)
    # inputs; empty: one source, or every window of both equally likely.
    mix_weights: tuple[float, ...] = ()
    latent_action_weight: float = 0.48
    latent_state_weight: float = 0.48
    text_weight: float = 0.02  # BPE text CE; MiniLM features are inputs only, so it has no text loss
    init_from: str = ""  # a Hugging Face LLaMA checkpoint (safetensors, optionally sharded) for the decoder
    lr: float = 1e-3
    warmup_steps: int = 0
    weight_decay: float = 0.0
    max_grad_norm: float = 1.0
    batch_size: int = 8
    steps: int = 30
    fsdp: int = 1
    holdout_every: int = 10  # every n-th episode is held out; validation losses are measured on them
    eval_windows: int = 64
    log_every: int = 5
    checkpoint_every: int = 10
    max_to_keep: int = 2


@dataclass(frozen=True)
class FinetuneConfig:
    """Action decoder over the pretrained model: flow matching (ViPRA-FM) or action bins (ViPRA-AR)."""

    init: Literal["pretrained", "scratch"] = "pretrained"  # scratch: same architecture, random init (baseline)
    head: Literal["fm", "ar"] = "fm"
    action_chunk: int = 14  # actions per chunk, at finetuning and inference (1: the -AC ablation); <= data.horizon
    action_attention: Literal["causal", "bidirectional"] = "causal"  # FM action block: ViPRA causal, pi0 bidirectional
    bins: int = 256  # AR: quantile bins per action dimension
    future_frame_loss: bool = False  # +SP3: the future frame before the actions: its CE, generated at inference
    future_frame_weight: float = 1.0
    num_demos: int = 4  # training demos used (the first n of the artifact's training split), 0 = all
    flow_steps: int = 10  # Euler steps at inference
    time_beta_a: float = 1.5  # B ~ Beta(a, b), t = (1 - sigma_min)(1 - B); x_t = (1 - (1 - sigma) t) eps + t a
    time_beta_b: float = 1.0
    sigma_min: float = 0.001
    dropout: float = 0.1  # in the noisy-action encoder
    # random crop-resize + colour jitter of the training frames before tokenising (official img_aug); never at eval
    augment: bool = False
    lr: float = 1e-3
    warmup_steps: int = 0
    weight_decay: float = 0.0
    max_grad_norm: float = 1.0
    batch_size: int = 8
    steps: int = 30
    fsdp: int = 1
    eval_windows: int = 32  # windows of the validation demos whose sampled chunks are scored
    log_every: int = 5
    checkpoint_every: int = 10
    max_to_keep: int = 2


@dataclass(frozen=True)
class EvalConfig:
    """Closed-loop evaluation on the four SIMPLER Bridge tasks (`evals/bridge.py`), on device, batched."""

    tasks: tuple[str, ...] = SIMPLER_TASKS
    variants: tuple[str, ...] = ("grid",)  # grid (SIMPLER's 24 layouts), random (training look), held_out
    episodes: int = 2  # per task and variant (grid ids cycle 0..23; SIMPLER: 24)
    seeds: int = 1  # k: every episode is run k times with another policy seed (and another draw off the grid)
    max_steps: int = 30  # episode length cap; 0: SIMPLER's (60, eggplant 120). Tiny demos last 20 steps
    execute_steps: int = 7  # actions executed per chunk before replanning (14: open loop); <= finetune.action_chunk
    num_envs: int = 8  # episodes simulated at once
    segment_steps: int = 30  # control steps per compiled call (SIMPLER's episodes last 60, eggplant 120)
    record_per_batch: int = 8  # episodes per batch whose frames are kept (montage candidates)
    montage_episodes: int = 8  # successes and failures in `montage.mp4`
    smoothness_episodes: int = 16  # executed action sequences kept in `actions.npz` for the smoothness figure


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
    prefetch: int = 4  # episodes decoded ahead of the writer (bounded: memory holds at most this many)


@dataclass(frozen=True)
class Config:
    preset: str = "tiny"
    data: DataConfig = field(default_factory=DataConfig)
    collect: CollectConfig = field(default_factory=CollectConfig)
    latent: LatentConfig = field(default_factory=LatentConfig)
    tokenizer: TokenizerConfig = field(default_factory=TokenizerConfig)
    pretrain: PretrainConfig = field(default_factory=PretrainConfig)
    finetune: FinetuneConfig = field(default_factory=FinetuneConfig)
    eval: EvalConfig = field(default_factory=EvalConfig)
    physics: SimConfig = field(default_factory=SimConfig)
    ingest: IngestConfig = field(default_factory=IngestConfig)


SECTIONS = tuple(f.name for f in dataclasses.fields(Config) if f.name != "preset")


def _tiny() -> Config:
    # the flow term kicks in mid-run, on a cheap estimator, so CI exercises the whole loss
    return Config(
        preset="tiny",
        latent=LatentConfig(flow_kickin_step=15, flow_warmup_steps=10, flow_levels=2, flow_warps=1, flow_iters=10),
    )


def _small() -> Config:
    # Sized so that collect -> latent -> tokenizer -> pretrain -> finetune (ViPRA-FM and Scratch-FM) -> both evals
    # fit about 20 minutes of one H100/H200 (the GPU lease here is 30 minutes a session). An H200 run with steps
    # cut to 600/500/600/500 took: videos 94 s, latent 167 s, tokenizer 42 s, pretrain 58 s, finetune 31 s.
    return Config(
        preset="small",
        data=DataConfig(image_size=64),
        collect=CollectConfig(
            video_episodes_per_task=96,
            hand_episodes_per_task=64,
            play_episodes=128,
            demo_episodes=100,
            val_demo_episodes=20,
            max_steps=60,
            num_envs=512,
        ),
        latent=LatentConfig(
            frames=8,
            patch_size=8,
            dim=256,
            vit_depth=4,
            vit_heads=8,
            enc_depth=4,
            dec_depth=4,
            heads=8,
            dim_head=32,
            code_grid=2,
            lr=3e-4,
            warmup_steps=150,
            batch_size=64,
            steps=1_000,
            flow_kickin_step=600,
            flow_warmup_steps=200,
            max_codebook_update_step=900,  # replacements through 90 % of the run (official: 120k of 300k)
            log_every=50,
            checkpoint_every=500,
            label_batch=256,
        ),
        tokenizer=TokenizerConfig(
            levels=(8, 8, 8),
            channels=96,
            res_blocks=1,
            lpips_weight=0.1,
            lr=1e-3,
            warmup_steps=200,
            batch_size=128,
            steps=800,
            log_every=100,
            checkpoint_every=500,
            token_batch=1024,
        ),
        pretrain=PretrainConfig(
            width=512,
            depth=8,
            heads=8,
            kv_heads=8,
            mlp_dim=1536,
            dtype="bfloat16",
            text_len=24,
            lr=3e-4,
            warmup_steps=200,
            weight_decay=0.01,
            batch_size=64,
            steps=1_200,
            eval_windows=512,
            log_every=100,
            checkpoint_every=500,
        ),
        finetune=FinetuneConfig(
            num_demos=100,
            augment=True,
            lr=1e-4,
            warmup_steps=100,
            batch_size=64,
            steps=1_000,
            eval_windows=256,
            log_every=100,
            checkpoint_every=500,
        ),
        eval=EvalConfig(
            max_steps=0,
            variants=("grid", "held_out"),
            episodes=24,
            seeds=10,
            num_envs=960,
            segment_steps=60,
            record_per_batch=4,
            montage_episodes=16,
            smoothness_episodes=64,
        ),
    )


def _cpu() -> Config:
    # Between tiny and small: collect -> latent -> tokenizer -> pretrain -> ViPRA-FM and Scratch-FM -> both evals on
    # a 2-core CPU, with MuJoCo C physics (`physics.backend native`), sized by estimate for <= 90 minutes from the
    # measured native rates (benchmarks/RESULTS.md, "Native physics"): ~350 actionless episodes against 100 demos,
    # 24 layouts x 4 seeds = 96 episodes per task on the grid and the held-out variant.
    return Config(
        preset="cpu",
        data=DataConfig(image_size=64),
        collect=CollectConfig(
            video_episodes_per_task=48,
            hand_episodes_per_task=24,
            play_episodes=64,
            demo_episodes=100,
            val_demo_episodes=20,
            max_steps=60,
            num_envs=64,
        ),
        latent=LatentConfig(
            frames=6,
            dim=64,
            vit_depth=2,
            vit_heads=4,
            enc_depth=2,
            dec_depth=2,
            heads=4,
            dim_head=16,
            lr=1e-3,
            warmup_steps=50,
            batch_size=16,
            steps=600,
            flow_kickin_step=400,
            flow_warmup_steps=100,
            max_codebook_update_step=540,
            log_every=25,
            checkpoint_every=200,
            label_batch=64,
        ),
        tokenizer=TokenizerConfig(
            levels=(8, 8, 8),
            channels=48,
            patch=2,  # 0.95 s/step instead of 6 s here, at the same PSNR and code usage over 160 steps
            batch_size=32,
            steps=600,
            log_every=50,
            checkpoint_every=200,
            token_batch=128,
        ),
        pretrain=PretrainConfig(
            width=128,
            depth=4,
            heads=4,
            kv_heads=4,
            mlp_dim=384,
            lr=1e-3,
            warmup_steps=50,
            batch_size=32,
            steps=800,
            eval_windows=128,
            log_every=50,
            checkpoint_every=200,
        ),
        finetune=FinetuneConfig(
            num_demos=100,
            lr=3e-4,
            warmup_steps=50,
            batch_size=32,
            steps=800,
            eval_windows=128,
            log_every=50,
            checkpoint_every=200,
        ),
        eval=EvalConfig(
            max_steps=0,
            variants=("grid", "held_out"),
            episodes=24,
            seeds=4,
            num_envs=64,
            segment_steps=60,
            record_per_batch=4,
            montage_episodes=16,
            smoothness_episodes=32,
        ),
        physics=SimConfig(backend="native"),
    )


def _paper() -> Config:
    # docs/sources.md §1 (LAQ), §2 (policy); not trainable here, but must build, shard and step.
    return Config(
        preset="paper",
        data=DataConfig(image_size=224),
        collect=CollectConfig(
            video_episodes_per_task=6_000,
            hand_episodes_per_task=6_000,
            play_episodes=6_000,
            demo_episodes=100,  # SIMPLER: 100 multi-task trajectories (paper)
            val_demo_episodes=20,
            max_steps=60,
            num_envs=4096,
        ),
        latent=LatentConfig(
            frames=8,
            patch_size=14,
            dim=768,
            vit_depth=12,
            vit_heads=12,
            vit_registers=4,
            enc_depth=6,
            dec_depth=8,
            heads=16,
            dim_head=64,
            quant_dim=32,
            codebook_size=8,
            code_grid=4,
            discard_threshold=0.015,
            max_codebook_update_step=120_000,
            lpips_weight=0.5,
            lpips_net="vgg",
            flow_weight=0.1,
            flow_kickin_step=60_000,
            flow_warmup_steps=10_000,
            lr=1e-4,
            weight_decay=0.0,
            max_grad_norm=6.0,
            batch_size=18,
            steps=300_000,
            log_every=100,
            checkpoint_every=1_000,
            label_batch=256,
        ),
        tokenizer=TokenizerConfig(
            levels=(8, 8, 8, 4, 4),  # 8192 codes, as LWM's VQGAN
            channels=128,
            downsample=16,  # 14 x 14 tokens at 224 px (LWM: 16 x 16 at 256 px)
            res_blocks=2,
            lpips_weight=0.1,
            lr=1e-4,
            batch_size=64,
            steps=100_000,
            log_every=100,
            checkpoint_every=1_000,
            token_batch=1024,
        ),
        pretrain=PretrainConfig(
            width=4096,
            depth=32,
            heads=32,
            kv_heads=32,
            mlp_dim=11008,
            rope_theta=50_000_000.0,
            dtype="bfloat16",
            remat="full",
            text_len=128,
            latent_action_weight=0.48,
            latent_state_weight=0.48,
            text_weight=0.02,
            lr=4e-5,
            weight_decay=0.0,
            batch_size=320,
            steps=50_001,
            fsdp=8,
            log_every=100,
            checkpoint_every=1_000,
        ),
        finetune=FinetuneConfig(  # steps: the paper's SIMPLER finetune (the LIBERO script runs 30k)
            num_demos=100,
            augment=True,
            lr=4e-4,
            batch_size=512,
            steps=12_000,
            log_every=100,
            checkpoint_every=1_000,
        ),
        eval=EvalConfig(
            max_steps=0,
            variants=("grid", "random", "held_out"),
            episodes=24,
            seeds=10,
            num_envs=240,
            segment_steps=60,
            record_per_batch=4,
            montage_episodes=16,
            smoothness_episodes=64,
        ),
    )


PRESETS = {"tiny": _tiny, "cpu": _cpu, "small": _small, "paper": _paper}


def preset(name: str) -> Config:
    if name not in PRESETS:
        raise ConfigError(f"preset: unknown preset {name!r}; expected one of {sorted(PRESETS)}")
    return PRESETS[name]()


# ---------------------------------------------------------------- typed values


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


def _unknown(key: str, name: str, known: Sequence[str]) -> ConfigError:
    close = [k for k in known if k.startswith(name)][:1] or difflib.get_close_matches(name, known, n=1)
    hint = f" (did you mean {close[0]!r}?)" if close else ""
    return ConfigError(f"{key}: unknown key{hint}; expected one of {', '.join(known)}")


def _section_fields(section_cls: type) -> dict[str, Any]:
    hints = typing.get_type_hints(section_cls)
    return {f.name: hints[f.name] for f in dataclasses.fields(section_cls)}


def override(cfg: Config, overrides: Mapping[str, Any]) -> Config:
    """Return `cfg` with dotted-key overrides applied (`{"latent.lr": "3e-4"}`); refuses unknown keys."""
    updates: dict[str, dict[str, Any]] = {}
    for key, raw in overrides.items():
        section, _, name = key.partition(".")
        if section not in SECTIONS:
            raise _unknown(key, section, SECTIONS)
        if not name:
            raise ConfigError(f"{key}: expected a dotted key like {section}.<field>")
        fields = _section_fields(type(getattr(cfg, section)))
        if name not in fields:
            raise _unknown(key, name, list(fields))
        updates.setdefault(section, {})[name] = _coerce(key, fields[name], raw)
    return dataclasses.replace(cfg, **{s: dataclasses.replace(getattr(cfg, s), **kv) for s, kv in updates.items()})


def to_dict(obj: Any) -> dict[str, Any]:
    """A JSON-ready dict of a config or a section (tuples become lists)."""
    out = {}
    for f in dataclasses.fields(obj):
        v = getattr(obj, f.name)
        out[f.name] = to_dict(v) if dataclasses.is_dataclass(v) else list(v) if isinstance(v, tuple) else v
    return out


def from_dict(d: Mapping[str, Any]) -> Config:
    """Rebuild a Config from `to_dict` output (a manifest's config), refusing unknown or mistyped keys."""
    d = dict(d)
    base = preset(d.pop("preset", "tiny"))
    flat = {}
    for section, values in d.items():
        if section not in SECTIONS:
            raise _unknown(section, section, SECTIONS)
        if not isinstance(values, Mapping):
            raise ConfigError(f"{section}: expected a mapping of fields, got {values!r}")
        flat.update({f"{section}.{k}": v for k, v in values.items()})
    return override(base, flat)


def parse_args(argv: Sequence[str], default_preset: str = "tiny") -> tuple[Config, list[str]]:
    """Parse `--preset NAME` and `--section.key VALUE` / `--section.key=VALUE`; return (config, other args).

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
