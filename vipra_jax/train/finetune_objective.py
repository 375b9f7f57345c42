"""The finetuning objectives: flow matching (ViPRA-FM) or action-bin cross-entropy (ViPRA-AR), + SP3.

FM, exactly as the official code (docs/sources.md §2): B ~ Beta(a, b), t = (1 - sigma) (1 - B) (t = 0 noise,
t = 1 data, so most samples sit near the noise end), x_t = (1 - (1 - sigma) t) eps + t a, target velocity
v = a - (1 - sigma) eps, loss = mean ||v_hat - v||^2 over the chunk. In the paper's s = 1 - t this is
u_s = s eps + (1 - s) a. +SP3 puts the future frame between the prefix and the actions (the actions attend to it)
and adds its token CE (`future_frame_weight`). `with_augmented_frames` wraps either loss for `finetune.augment`:
the batch then carries pixels, augmented and tokenised by the frozen image tokenizer inside the step.
"""

from __future__ import annotations

from dataclasses import dataclass

import jax
import jax.numpy as jnp
from flax import nnx

from vipra_jax.data.augment import AugmentConfig, augment_images
from vipra_jax.models.policy_model import PolicyModel
from vipra_jax.train.pretrain_objective import cross_entropy


@dataclass(frozen=True)
class FlowMatching:
    beta_a: float = 1.5
    beta_b: float = 1.0
    sigma_min: float = 0.001


def sample_time(key, b: int, fm: FlowMatching):
    return (1 - fm.sigma_min) * (1 - jax.random.beta(key, fm.beta_a, fm.beta_b, (b,)))


def make_loss_fn(fm: FlowMatching, future_frame_weight: float = 1.0):
    """Batches: prefix fields + `actions` [B, H, A] (normalised) for FM or `action_tokens` [B, H*A] for AR."""

    def loss_fn(model: PolicyModel, batch, step, key, frozen):
        del step, frozen
        k_t, k_eps, k_drop = jax.random.split(key, 3)
        sp3 = model.action.future_frame_loss
        metrics = {}
        if model.action.kind == "fm":
            a = batch["actions"].astype(jnp.float32)
            t = sample_time(k_t, a.shape[0], fm)
            eps = jax.random.normal(k_eps, a.shape)
            x_t = (1 - (1 - fm.sigma_min) * t)[:, None, None] * eps + t[:, None, None] * a
            target = a - (1 - fm.sigma_min) * eps
            h, aux = model.full_forward(batch, model.embed_noisy_actions(x_t, t, k_drop), with_future=sp3)
            v = model.action_out(h).astype(jnp.float32)
            loss = metrics["fm"] = jnp.mean((v - target) ** 2)
        else:
            tokens = batch["action_tokens"]
            emb = model.embed_action_tokens(tokens)
            h, aux = model.full_forward(batch, emb, with_future=sp3)
            # position p - 1 + j predicts token j: shift by one, the first from the last context position
            logits = model.bin_head(jnp.concatenate([aux.pop("last_context"), h[:, :-1]], axis=1)).astype(jnp.float32)
            loss, metrics["acc/actions"] = cross_entropy(logits, tokens)
            metrics["ce/actions"] = loss
        if sp3:
            ce, metrics["acc/future"] = cross_entropy(aux["future"], batch["future"])
            metrics["ce/future"] = ce
            loss = loss + future_frame_weight * ce
        metrics["loss"] = loss
        return loss, metrics

    return loss_fn


def with_augmented_frames(loss_fn, tokenizer_graphdef: nnx.GraphDef, cfg: AugmentConfig | None = None):
    """`loss_fn` on batches of pixels: `images` uint8 [B, 2, H, W, 3] (frames t-1, t) and, for +SP3, `future_images`
    [B, H, W, 3]; each image is augmented on its own (`data.augment`), then tokenised by the frozen tokenizer, whose
    weights come as the step's `frozen` argument (never optimised), into the `frames` / `future` tokens."""
    cfg = cfg or AugmentConfig()

    def wrapped(model: PolicyModel, batch, step, key, frozen):
        k_aug, k_loss = jax.random.split(key)
        tokenizer = nnx.merge(tokenizer_graphdef, frozen)
        images = batch["images"]
        b = images.shape[0]
        sp3 = model.action.future_frame_loss
        pixels = [images.reshape(b * 2, *images.shape[2:])] + ([batch["future_images"]] if sp3 else [])
        x = augment_images(k_aug, jnp.concatenate(pixels).astype(jnp.float32) / 255.0, cfg)
        tokens = jax.lax.stop_gradient(tokenizer.tokenize(x)).reshape(x.shape[0], -1).astype(jnp.int32)
        out = {k: v for k, v in batch.items() if k not in ("images", "future_images")}
        out["frames"] = tokens[: 2 * b].reshape(b, 2, -1)
        if sp3:
            out["future"] = tokens[2 * b :]
        return loss_fn(model, out, step, k_loss, None)

    return wrapped
