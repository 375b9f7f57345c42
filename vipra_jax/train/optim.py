"""AdamW with global-norm clipping, linear warm-up, per-module learning-rate multipliers and a no-decay mask, as a
section's `optim` part (`config.OptimConfig`) describes it.

Biases, norms, codebooks, position embeddings and special tokens get no weight decay (as the official LAQ trainer).
A multiplier applies to every parameter whose path (`encoder_vit/blocks/0/attn/qkv/kernel`) starts with its prefix:
the official code finetunes a pretrained DINOv2 encoder at 0.1x the learning rate.
"""

from __future__ import annotations

import jax
import optax

from vipra_jax.config import OptimConfig

NO_DECAY_NAMES = ("bias", "scale", "codebook", "pos_embed", "dec_pos", "cls_token", "register_tokens", "ls1", "ls2")


def path_str(path) -> str:
    parts = []
    for k in path:
        for attr in ("key", "name", "idx"):
            if hasattr(k, attr):
                parts.append(str(getattr(k, attr)))
                break
    return "/".join(parts)


def decays(path: str) -> bool:
    return not any(part in NO_DECAY_NAMES or "norm" in part for part in path.split("/"))


def lr_multiplier(path: str, multipliers: tuple[tuple[str, float], ...]) -> float:
    for prefix, mult in multipliers:
        if path == prefix or path.startswith(prefix.rstrip("/") + "/"):
            return mult
    return 1.0


def _scale_by_tree(factors) -> optax.GradientTransformation:
    def update(updates, state, params=None):
        del params
        return jax.tree.map(lambda u, f: u * f, updates, factors), state

    return optax.GradientTransformation(lambda params: optax.EmptyState(), update)


def build_optimizer(
    cfg: OptimConfig, params, lr_multipliers: tuple[tuple[str, float], ...] = ()
) -> optax.GradientTransformation:
    """The optimiser for `params` (an nnx.State of nnx.Param values, or any pytree); `lr_multipliers` are
    (path prefix, multiplier) pairs."""
    paths = jax.tree_util.tree_map_with_path(lambda p, _: path_str(p), params)
    schedule = optax.linear_schedule(cfg.lr / max(cfg.warmup_steps, 1), cfg.lr, max(cfg.warmup_steps, 1))
    schedule = schedule if cfg.warmup_steps else optax.constant_schedule(cfg.lr)
    parts = [optax.clip_by_global_norm(cfg.max_grad_norm)] if cfg.max_grad_norm > 0 else []
    parts.append(
        optax.adamw(schedule, b1=cfg.b1, b2=cfg.b2, weight_decay=cfg.weight_decay, mask=jax.tree.map(decays, paths))
    )
    if lr_multipliers:
        parts.append(_scale_by_tree(jax.tree.map(lambda p: lr_multiplier(p, lr_multipliers), paths)))
    return optax.chain(*parts)
