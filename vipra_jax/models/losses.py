"""The token losses the models share: mean cross-entropy and accuracy over masked positions (pretraining's
segments, the AR head's bins, +SP3's future frame)."""

from __future__ import annotations

import jax
import jax.numpy as jnp
from jaxtyping import Array, Float, Int


def cross_entropy(
    logits: Float[Array, "... V"], targets: Int[Array, "..."], mask: Array | None = None
) -> tuple[Float[Array, ""], Float[Array, ""]]:
    """Mean token cross-entropy and accuracy over the (masked) positions."""
    logp = jax.nn.log_softmax(logits, axis=-1)
    nll = -jnp.take_along_axis(logp, targets[..., None].astype(jnp.int32), axis=-1)[..., 0]
    hit = (jnp.argmax(logits, axis=-1) == targets).astype(jnp.float32)
    m = jnp.ones_like(nll) if mask is None else mask.astype(jnp.float32)
    denom = jnp.maximum(m.sum(), 1.0)
    return (nll * m).sum() / denom, (hit * m).sum() / denom
