"""The named configs: `tiny` (CI), `cpu` (a 2-core machine), `small` (one GPU), `paper` (the published shapes).

Each preset is the schema's defaults (`vipra_jax.config`) plus the dotted keys it sets, the same keys the command
line takes, so a preset reads as its difference from the defaults and is checked like any override. Config data
only: it is left out of code versions (`code_version.CONFIG_MODULES`), its values reach an id as config values.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from typing import Any

from vipra_jax.config import Config
from vipra_jax.config_cli import override


def _preset(name: str, keys: Mapping[str, Any]) -> Config:
    return override(Config(preset=name), keys)


def tiny() -> Config:
    # the flow term kicks in mid-run, on a cheap estimator, so CI exercises the whole loss; MuJoCo C physics, as on
    # any CPU: MJX's step compiles for ~30 s per program shape on 2 cores, longer than tiny's whole collect takes
    # natively (the MJX programs have their own tests: tests/test_envs.py, the expert loop, tests/test_replay_demos.py)
    return _preset(
        "tiny",
        {
            "physics.backend": "native",
            # the LAM whose codes carry the motion (docs/latent_actions.md): position-free latents, a decoder from the
            # copy of frame t that sees frame t alone, berHu pixels (tiny: MSE); `paper` keeps the official layout
            "latent.model.time_padding": "none",
            "latent.model.quantize_delta": True,
            "latent.model.residual_decoder": True,
            "latent.model.decoder_context": "previous",
            "latent.pixel_loss": "mse",  # cpu/small: berhu; tiny's 30-step smoke run keeps mse (latent_actions.md)
            "latent.flow_kickin_step": 15,
            "latent.flow_warmup_steps": 10,
            "latent.flow_levels": 2,
            "latent.flow_warps": 1,
            "latent.flow_iters": 10,
        },
    )


def small() -> Config:
    # Sized so that collect -> latent -> tokenizer -> pretrain -> finetune (ViPRA-FM and Scratch-FM) -> both evals
    # fit one 30-minute lease of one H100/H200. With three chains sharing an H100 (2026-12-25) the stages took:
    # videos 116 s, LAM 300 s, tokenizer 67 s, pretrain 226 s, finetune 517 s (ViPRA-FM) / 693 s (Scratch-FM) at
    # 6000 steps, an evaluation 255-297 s; alone on the card each is faster.
    return _preset(
        "small",
        {
            "data.image_size": 64,
            "collect.video_episodes_per_task": 96,
            "collect.hand_episodes_per_task": 64,
            "collect.play_episodes": 128,
            "collect.demo_episodes": 100,
            "collect.val_demo_episodes": 20,
            "collect.max_steps": 60,
            "collect.num_envs": 512,
            "latent.frames": 8,
            # the LAM whose codes carry the motion (docs/latent_actions.md): position-free latents, a decoder from the
            # copy of frame t that sees frame t alone, berHu pixels; `paper` keeps the official layout
            "latent.model.time_padding": "none",
            "latent.model.quantize_delta": True,
            "latent.model.residual_decoder": True,
            "latent.model.decoder_context": "previous",
            "latent.pixel_loss": "berhu",
            "latent.model.patch_size": 8,
            "latent.model.dim": 256,
            "latent.model.vit_depth": 4,
            "latent.model.vit_heads": 8,
            "latent.model.enc_depth": 4,
            "latent.model.dec_depth": 4,
            "latent.model.heads": 8,
            "latent.model.dim_head": 32,
            "latent.model.code_grid": 2,
            "latent.optim.lr": 3e-4,
            "latent.optim.warmup_steps": 150,
            "latent.run.batch_size": 64,
            "latent.run.steps": 1_000,
            "latent.run.log_every": 50,
            "latent.runtime.checkpoint_every": 500,
            "latent.flow_kickin_step": 600,
            "latent.flow_warmup_steps": 200,
            "latent.max_codebook_update_step": 900,  # replacements through 90 % of the run (official: 120k of 300k)
            "latent.label_batch": 256,
            "tokenizer.model.levels": (8, 8, 8),
            "tokenizer.model.channels": 96,
            "tokenizer.model.res_blocks": 1,
            "tokenizer.lpips_weight": 0.1,
            "tokenizer.optim.lr": 1e-3,
            "tokenizer.optim.warmup_steps": 200,
            "tokenizer.run.batch_size": 128,
            "tokenizer.run.steps": 800,
            "tokenizer.run.log_every": 100,
            "tokenizer.runtime.checkpoint_every": 500,
            "tokenizer.token_batch": 1024,
            "pretrain.model.width": 512,
            "pretrain.model.depth": 8,
            "pretrain.model.heads": 8,
            "pretrain.model.kv_heads": 8,
            "pretrain.model.mlp_dim": 1536,
            "pretrain.model.dtype": "bfloat16",
            "pretrain.model.text_len": 24,
            "pretrain.optim.lr": 3e-4,
            "pretrain.optim.warmup_steps": 200,
            "pretrain.optim.weight_decay": 0.01,
            "pretrain.run.batch_size": 64,
            "pretrain.run.steps": 1_200,
            "pretrain.run.log_every": 100,
            "pretrain.runtime.checkpoint_every": 500,
            "pretrain.eval_windows": 512,
            "finetune.num_demos": 100,
            "finetune.augment": True,
            "finetune.optim.lr": 1e-4,
            "finetune.optim.warmup_steps": 100,
            "finetune.run.batch_size": 64,
            # 6000 steps with the 1000- and 3000-step snapshots kept for the budget curve: every policy was still
            # rising at 1000 (benchmarks/RESULTS.md, "The token policies at 6000 steps, the budget curves...")
            "finetune.run.steps": 6_000,
            "finetune.run.snapshot_steps": (1_000, 3_000),
            "finetune.run.log_every": 100,
            "finetune.runtime.checkpoint_every": 500,
            "finetune.eval_windows": 256,
            # pixel tokens beside the image tokens (docs/differences.md, "The policy's pixel tokens"): both FM
            # policies four to six times better than on 64 FSQ tokens alone
            # (RESULTS.md, "Pixel tokens beside the image tokens"); the baseline's ResNet layout
            "finetune.model.pixel_encoder": "resnet",
            "finetune.model.pixel_widths": (32, 64, 128, 256),
            "finetune.model.pixel_blocks": 2,
            "finetune.model.pixel_groups": 8,
            "finetune.model.pixel_keypoints": 32,
            # the same pixel tokens in pretraining (docs/differences.md, "Pixel tokens in pretraining"), so that
            # ViPRA's policy starts from a pretrained encoder too: 23.1 against 19.5 % on the grid with a fresh one
            # (RESULTS.md, "Pixel tokens at seed 1, and pixel tokens in pretraining...", one seed)
            "pretrain.model.pixel_encoder": "resnet",
            "pretrain.model.pixel_widths": (32, 64, 128, 256),
            "pretrain.model.pixel_blocks": 2,
            "pretrain.model.pixel_groups": 8,
            "pretrain.model.pixel_keypoints": 32,
            # the visuomotor baseline (docs/baseline.md): ResNet-18's layout at 64 px, ~100 epochs of the 100 demos
            "finetune.visuomotor.widths": (32, 64, 128, 256),
            "finetune.visuomotor.blocks": 2,
            "finetune.visuomotor.groups": 8,
            "finetune.visuomotor.keypoints": 32,
            "finetune.visuomotor.feature_dim": 256,
            "finetune.visuomotor.denoiser_width": 256,
            "finetune.visuomotor.denoiser_blocks": 3,
            "finetune.visuomotor.optim.lr": 3e-4,
            "finetune.visuomotor.optim.warmup_steps": 200,
            "finetune.visuomotor.optim.weight_decay": 1e-6,
            "finetune.visuomotor.run.batch_size": 128,
            "finetune.visuomotor.run.steps": 5_000,
            "finetune.visuomotor.run.log_every": 100,
            "eval.max_steps": 0,
            "eval.variants": ("grid", "held_out"),
            "eval.episodes": 24,
            "eval.seeds": 10,
            "eval.num_envs": 960,
            "eval.segment_steps": 60,
            "eval.record_per_batch": 8,  # 2 batches of 960: 16 recorded, the montage's 16
            "eval.montage_episodes": 16,
            "eval.smoothness_episodes": 64,
        },
    )


def cpu() -> Config:
    # Between tiny and small: collect -> latent -> tokenizer -> pretrain -> ViPRA-FM and Scratch-FM -> both evals on
    # a 2-core CPU, with MuJoCo C physics (`physics.backend native`), sized by estimate for <= 90 minutes from the
    # measured native rates (benchmarks/RESULTS.md, "Native physics"): ~350 actionless episodes against 100 demos,
    # 24 layouts x 4 seeds = 96 episodes per task on the grid and the held-out variant.
    return _preset(
        "cpu",
        {
            "data.image_size": 64,
            "collect.video_episodes_per_task": 48,
            "collect.hand_episodes_per_task": 24,
            "collect.play_episodes": 64,
            "collect.demo_episodes": 100,
            "collect.val_demo_episodes": 20,
            "collect.max_steps": 60,
            "collect.num_envs": 64,
            "latent.frames": 6,
            # the LAM whose codes carry the motion (docs/latent_actions.md): position-free latents, a decoder from the
            # copy of frame t that sees frame t alone, berHu pixels; `paper` keeps the official layout
            "latent.model.time_padding": "none",
            "latent.model.quantize_delta": True,
            "latent.model.residual_decoder": True,
            "latent.model.decoder_context": "previous",
            "latent.pixel_loss": "berhu",
            "latent.model.dim": 64,
            "latent.model.vit_depth": 2,
            "latent.model.vit_heads": 4,
            "latent.model.enc_depth": 2,
            "latent.model.dec_depth": 2,
            "latent.model.heads": 4,
            "latent.model.dim_head": 16,
            "latent.optim.lr": 1e-3,
            "latent.optim.warmup_steps": 50,
            "latent.run.batch_size": 16,
            "latent.run.steps": 600,
            "latent.run.log_every": 25,
            "latent.runtime.checkpoint_every": 200,
            "latent.flow_kickin_step": 400,
            "latent.flow_warmup_steps": 100,
            "latent.max_codebook_update_step": 540,
            "latent.label_batch": 64,
            "tokenizer.model.levels": (8, 8, 8),
            "tokenizer.model.channels": 48,
            # 0.95 s/step instead of 6 s here, at the same PSNR and code usage over 160 steps
            "tokenizer.model.patch": 2,
            "tokenizer.run.batch_size": 32,
            "tokenizer.run.steps": 600,
            "tokenizer.run.log_every": 50,
            "tokenizer.runtime.checkpoint_every": 200,
            "tokenizer.token_batch": 128,
            "pretrain.model.width": 128,
            "pretrain.model.depth": 4,
            "pretrain.model.heads": 4,
            "pretrain.model.kv_heads": 4,
            "pretrain.model.mlp_dim": 384,
            "pretrain.optim.lr": 1e-3,
            "pretrain.optim.warmup_steps": 50,
            "pretrain.run.batch_size": 32,
            "pretrain.run.steps": 800,
            "pretrain.run.log_every": 50,
            "pretrain.runtime.checkpoint_every": 200,
            "pretrain.eval_windows": 128,
            "finetune.num_demos": 100,
            "finetune.optim.lr": 3e-4,
            "finetune.optim.warmup_steps": 50,
            "finetune.run.batch_size": 32,
            "finetune.run.steps": 800,
            "finetune.run.log_every": 50,
            "finetune.runtime.checkpoint_every": 200,
            "finetune.eval_windows": 128,
            # the token policies' pixel encoder, when finetune.model.pixel_encoder resnet turns it on: the baseline's
            # ResNet layout below (off, these keys reach no id)
            "finetune.model.pixel_widths": (16, 32, 64),
            "finetune.model.pixel_stem_stride": 2,
            "finetune.model.pixel_groups": 8,
            # the same layout for pixel tokens in pretraining (pretrain.model.pixel_encoder resnet)
            "pretrain.model.pixel_widths": (16, 32, 64),
            "pretrain.model.pixel_stem_stride": 2,
            "pretrain.model.pixel_groups": 8,
            # the visuomotor baseline cut for 2 cores (stride-2 stem, three stages): 0.8-2.1 s a step of 32
            "finetune.visuomotor.widths": (16, 32, 64),
            "finetune.visuomotor.stem_stride": 2,
            "finetune.visuomotor.groups": 8,
            "finetune.visuomotor.feature_dim": 128,
            "finetune.visuomotor.denoiser_width": 128,
            "finetune.visuomotor.optim.lr": 3e-4,
            "finetune.visuomotor.optim.warmup_steps": 50,
            "finetune.visuomotor.run.batch_size": 32,
            "finetune.visuomotor.run.steps": 1_000,
            "finetune.visuomotor.run.log_every": 50,
            "eval.max_steps": 0,
            "eval.variants": ("grid", "held_out"),
            "eval.episodes": 24,
            "eval.seeds": 4,
            "eval.num_envs": 64,
            "eval.segment_steps": 60,
            "eval.record_per_batch": 4,
            "eval.montage_episodes": 16,
            "eval.smoothness_episodes": 32,
            "physics.backend": "native",
        },
    )


def paper() -> Config:
    # docs/sources.md §1 (LAQ), §2 (policy); not trainable here, but must build, shard and step.
    return _preset(
        "paper",
        {
            "data.image_size": 224,
            "collect.video_episodes_per_task": 6_000,
            "collect.hand_episodes_per_task": 6_000,
            "collect.play_episodes": 6_000,
            "collect.demo_episodes": 100,  # SIMPLER: 100 multi-task trajectories (paper)
            "collect.val_demo_episodes": 20,
            "collect.max_steps": 60,
            "collect.num_envs": 4096,
            "latent.frames": 8,
            "latent.model.patch_size": 14,
            "latent.model.dim": 768,
            "latent.model.vit_depth": 12,
            "latent.model.vit_heads": 12,
            "latent.model.vit_registers": 4,
            "latent.model.enc_depth": 6,
            "latent.model.dec_depth": 8,
            "latent.model.heads": 16,
            "latent.model.dim_head": 64,
            "latent.model.quant_dim": 32,
            "latent.model.codebook_size": 8,
            "latent.model.code_grid": 4,
            "latent.discard_threshold": 0.015,
            "latent.max_codebook_update_step": 120_000,
            "latent.lpips_weight": 0.5,
            "latent.lpips_net": "vgg",
            "latent.flow_weight": 0.1,
            "latent.flow_kickin_step": 60_000,
            "latent.flow_warmup_steps": 10_000,
            "latent.optim.lr": 1e-4,
            "latent.optim.weight_decay": 0.0,
            "latent.optim.max_grad_norm": 6.0,
            "latent.run.batch_size": 18,
            "latent.run.steps": 300_000,
            "latent.run.log_every": 100,
            "latent.runtime.checkpoint_every": 1_000,
            "latent.label_batch": 256,
            "tokenizer.model.levels": (8, 8, 8, 4, 4),  # 8192 codes, as LWM's VQGAN
            "tokenizer.model.channels": 128,
            "tokenizer.model.downsample": 16,  # 14 x 14 tokens at 224 px (LWM: 16 x 16 at 256 px)
            "tokenizer.model.res_blocks": 2,
            "tokenizer.lpips_weight": 0.1,
            "tokenizer.optim.lr": 1e-4,
            "tokenizer.run.batch_size": 64,
            "tokenizer.run.steps": 100_000,
            "tokenizer.run.log_every": 100,
            "tokenizer.runtime.checkpoint_every": 1_000,
            "tokenizer.token_batch": 1024,
            "pretrain.model.width": 4096,
            "pretrain.model.depth": 32,
            "pretrain.model.heads": 32,
            "pretrain.model.kv_heads": 32,
            "pretrain.model.mlp_dim": 11008,
            "pretrain.model.rope_theta": 50_000_000.0,
            "pretrain.model.dtype": "bfloat16",
            "pretrain.model.remat": "full",
            "pretrain.model.text_len": 128,
            "pretrain.latent_action_weight": 0.48,
            "pretrain.latent_state_weight": 0.48,
            "pretrain.text_weight": 0.02,
            "pretrain.optim.lr": 4e-5,
            "pretrain.optim.weight_decay": 0.0,
            "pretrain.run.batch_size": 320,
            "pretrain.run.steps": 50_001,
            "pretrain.run.fsdp": 8,
            "pretrain.run.log_every": 100,
            "pretrain.runtime.checkpoint_every": 1_000,
            # steps: the paper's SIMPLER finetune (the LIBERO script runs 30k)
            "finetune.num_demos": 100,
            "finetune.augment": True,
            "finetune.optim.lr": 4e-4,
            "finetune.run.batch_size": 512,
            "finetune.run.steps": 12_000,
            "finetune.run.log_every": 100,
            "finetune.runtime.checkpoint_every": 1_000,
            # the token policies' pixel encoder, when finetune.model.pixel_encoder resnet turns it on: the baseline's
            # ResNet layout below (off, these keys reach no id)
            "finetune.model.pixel_widths": (32, 64, 128, 256),
            "finetune.model.pixel_blocks": 2,
            "finetune.model.pixel_groups": 8,
            "finetune.model.pixel_keypoints": 32,
            # the same layout for pixel tokens in pretraining (pretrain.model.pixel_encoder resnet), so that a policy
            # with both on loads the pretrained encoder
            "pretrain.model.pixel_widths": (32, 64, 128, 256),
            "pretrain.model.pixel_blocks": 2,
            "pretrain.model.pixel_groups": 8,
            "pretrain.model.pixel_keypoints": 32,
            # the visuomotor baseline (not in the paper): small's architecture, the paper's finetune steps
            "finetune.visuomotor.widths": (32, 64, 128, 256),
            "finetune.visuomotor.blocks": 2,
            "finetune.visuomotor.groups": 8,
            "finetune.visuomotor.keypoints": 32,
            "finetune.visuomotor.feature_dim": 256,
            "finetune.visuomotor.denoiser_width": 256,
            "finetune.visuomotor.denoiser_blocks": 3,
            "finetune.visuomotor.optim.warmup_steps": 500,
            "finetune.visuomotor.optim.weight_decay": 1e-6,
            "finetune.visuomotor.run.batch_size": 256,
            "finetune.visuomotor.run.steps": 12_000,
            "finetune.visuomotor.run.log_every": 100,
            "eval.max_steps": 0,
            "eval.variants": ("grid", "random", "held_out"),
            "eval.episodes": 24,
            "eval.seeds": 10,
            "eval.num_envs": 240,
            "eval.segment_steps": 60,
            "eval.record_per_batch": 4,
            "eval.montage_episodes": 16,
            "eval.smoothness_episodes": 64,
        },
    )


PRESETS: dict[str, Callable[[], Config]] = {"tiny": tiny, "cpu": cpu, "small": small, "paper": paper}
