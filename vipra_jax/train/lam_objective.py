"""The latent action model's training objective and NSVQ bookkeeping, for `train.state.make_train_step`.

`loss_fn` reconstructs frames 1..T-1 of each clip, adds the batch's code usage to the model's counts, keeps a
random sample of the batch's continuous latents (the restart pool) and reports perplexity and unique codes;
`post_update` replaces dead codes on the (scaled) official schedule inside the jitted step and reports how many it
replaced. `restart="copy"` is the official rule (a dead code becomes a copy of a used one); `restart="latent"` puts
it at a latent of the current batch (docs/latent_collapse.md says why the project uses that). The loss weights,
flow settings and the encoder's learning-rate multiplier come from the config's `latent` section (`loss_weights`,
`flow_config`, `lr_multipliers`; the optimiser is `latent.optim`), for the stage and the benchmark alike.
"""

from __future__ import annotations

from typing import Literal

import jax
import jax.numpy as jnp
from flax import nnx

from vipra_jax.config import Config
from vipra_jax.models import nsvq
from vipra_jax.models.lam import LatentActionModel, LossWeights, reconstruction_loss
from vipra_jax.models.lam_action_head import SupervisedLAM, action_loss
from vipra_jax.models.optical_flow import FlowConfig

# ------------------------------------------------------------ the `latent` section's settings


def loss_weights(cfg: Config) -> LossWeights:
    c = cfg.latent
    return LossWeights(
        c.lpips_weight,
        c.flow_weight,
        c.flow_kickin_step,
        c.flow_warmup_steps,
        changed_pixels=c.changed_pixel_weight,
        pixel_loss=c.pixel_loss,
        berhu_threshold=c.berhu_threshold,
    )


def flow_config(cfg: Config) -> FlowConfig:
    c = cfg.latent
    return FlowConfig(method=c.flow_method, levels=c.flow_levels, warps=c.flow_warps, iters=c.flow_iters)


def lr_multipliers(cfg: Config) -> tuple[tuple[str, float], ...]:
    """A pretrained encoder trains at `latent.pretrained_lr_mult` times the learning rate (official); with action
    supervision the LAM sits under `lam/` of the `SupervisedLAM`."""
    c = cfg.latent
    where = "lam/encoder_vit" if c.action_weight > 0 else "encoder_vit"
    return ((where, c.pretrained_lr_mult),) if c.pretrained_encoder else ()


# ------------------------------------------------------------ the objective


def make_loss_fn(
    weights: LossWeights, flow_cfg: FlowConfig, lpips_graphdef: nnx.GraphDef | None, action_weight: float = 0.0
):
    """Batches are {"frames": uint8 [B, T, H, W, 3], optional "mask": [B, T]}; `frozen` is the LPIPS state.

    With `action_weight` > 0 the model is a `SupervisedLAM` and the batch also holds "actions" [L, T-1, A], the
    normalised actions of the transitions of its last L clips (the labelled ones): every clip goes through the
    reconstruction loss, and the labelled ones add `action_weight` times the head's MSE on their continuous
    latents (LAOM's supervision, docs/latent_actions.md)."""

    def loss_fn(model: LatentActionModel | SupervisedLAM, batch, step, key, frozen):
        supervised = isinstance(model, SupervisedLAM)
        head, model = (model.head, model.lam) if supervised else (None, model)
        frames = batch["frames"].astype(jnp.float32) / 255.0
        mask = batch.get("mask")
        mask = jnp.ones(frames.shape[:2]) if mask is None else mask.astype(jnp.float32)
        k_model, k_pool = jax.random.split(key)
        recon, idx, z = model(frames, k_model)
        flat = jax.lax.stop_gradient(z.reshape(-1, z.shape[-1]))
        pool = model.restart_pool[...]
        pick = jax.random.choice(k_pool, flat.shape[0], (pool.shape[0],), replace=flat.shape[0] < pool.shape[0])
        model.restart_pool[...] = flat[pick].astype(pool.dtype)
        lpips = nnx.merge(lpips_graphdef, frozen) if lpips_graphdef is not None else None
        pair_mask = mask[:, 1:] * mask[:, :-1]
        loss, metrics = reconstruction_loss(
            recon, frames[:, 1:], pair_mask, step, weights, lpips, flow_cfg, previous=frames[:, :-1]
        )
        counts = nsvq.usage(idx, model.shape.codebook_size)
        model.usage[...] = model.usage[...] + counts
        metrics["batch_perplexity"] = nsvq.perplexity(counts)
        metrics["unique_codes"] = jnp.sum(counts > 0).astype(jnp.float32)
        if supervised:
            target = batch["actions"].astype(jnp.float32)
            labelled = z[-target.shape[0] :]
            act = action_loss(head(labelled), target, pair_mask[-target.shape[0] :])
            loss = loss + action_weight * act
            metrics["loss"], metrics["action_loss"] = loss, act
        return loss, metrics

    return loss_fn


def make_post_update(threshold: float, max_update_step: int, restart: Literal["copy", "latent"] = "copy"):
    def post_update(model: LatentActionModel | SupervisedLAM, step, key):
        model = model.lam if isinstance(model, SupervisedLAM) else model
        counts = model.usage[...]
        due = nsvq.replacement_due(step, max_update_step)
        candidates = model.restart_pool[...] if restart == "latent" else None
        codebook, reset = nsvq.replace_unused(model.codebook[...], counts, key, threshold, candidates)
        model.codebook[...] = jnp.where(due, codebook, model.codebook[...])
        model.usage[...] = jnp.where(due, reset, counts)
        dead = jnp.sum(counts / jnp.maximum(counts.sum(), 1) < threshold)
        return {"replaced_codes": jnp.where(due, dead, 0).astype(jnp.float32), "perplexity": nsvq.perplexity(counts)}

    return post_update
