"""The pretraining objective: 0.48 CE(latent actions) + 0.48 CE(future-frame tokens) + 0.02 CE(text), as official.

The current frame's token CE is reported, not trained on (the official code logs it the same way). A term whose
segment an ablation removed is absent from the loss and from the metrics.
"""

from __future__ import annotations

from dataclasses import dataclass

from jaxtyping import Array, Float

from vipra_jax.models.batch import TokenBatch
from vipra_jax.models.losses import cross_entropy
from vipra_jax.models.video_model import VideoModel


@dataclass(frozen=True)
class PretrainWeights:
    latent_action: float = 0.48
    latent_state: float = 0.48
    text: float = 0.02


def pretrain_losses(model: VideoModel, batch: TokenBatch) -> dict[str, Array]:
    """Per-term CE and accuracy: ce/{latents,future,text,frame}, acc/{...} for the segments the model has."""
    logits = model(batch)
    obs = batch.obs
    targets = {"frame": obs.frames[:, 1], "future": obs.future, "latents": None, "text": None}
    if "latents" in logits:
        targets["latents"] = batch.latents[:, : model.shape.latent_chunk]
    out = {}
    for name, lg in logits.items():
        mask = None
        if name == "text":
            tgt, mask = obs.text.ids[:, 1:], obs.text.valid[:, 1:]
        else:
            tgt = targets[name]
        out[f"ce/{name}"], out[f"acc/{name}"] = cross_entropy(lg, tgt, mask)
    return out


def total_loss(terms: dict[str, Array], w: PretrainWeights) -> Float[Array, ""]:
    weights = {"ce/latents": w.latent_action, "ce/future": w.latent_state, "ce/text": w.text}
    return sum(weights[k] * v for k, v in terms.items() if k in weights)


def make_loss_fn(weights: PretrainWeights):
    """For `train.state.make_train_step`: `TokenBatch`es as `data.token_windows` gathers them."""

    def loss_fn(model: VideoModel, batch, step, key, frozen):
        del step, key, frozen
        terms = pretrain_losses(model, batch)
        loss = total_loss(terms, weights)
        return loss, {"loss": loss, **terms}

    return loss_fn
