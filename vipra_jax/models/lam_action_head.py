"""Action supervision of the latent action model (LAOM-style; docs/latent_actions.md, "A little action supervision").

`ActionHead` maps the continuous latent of one transition (the encoder's output before quantisation, all its
`code_grid**2` vectors concatenated) to the normalised ground-truth action of that transition: a linear map, or one
hidden GELU layer. `SupervisedLAM` is the latent action model with that head beside it, the one module the
training step updates when the `latent` stage has labelled clips; the LAM inside it is the stage's artifact as
before (its weights alone go into `params.npz`), the head is saved beside it.

Why the continuous latent and not the codes: the hard codes have no gradient, and NSVQ's training output adds a
random fraction of the quantisation residual; the head on the latent before quantisation sends the action's
gradient straight into the encoder, and the codes inherit whatever the latent carries through the nearest-code
assignment. Whether they do is measured separately, by a probe on the codes (evals/lam_videos.py).
"""

from __future__ import annotations

from dataclasses import dataclass

import jax
import jax.numpy as jnp
from flax import nnx
from jaxtyping import Array, Float

from vipra_jax.models.lam import LatentActionModel


@dataclass(frozen=True)
class ActionHeadShape:
    latent_dim: int  # codes_per_transition * quant_dim of the LAM
    action_dim: int
    hidden: int = 0  # 0: linear; > 0: one hidden GELU layer of this width

    def __post_init__(self):
        if self.latent_dim < 1 or self.action_dim < 1 or self.hidden < 0:
            raise ValueError(f"latent.action_hidden: expected >= 0 with positive dims, got {self}")


class ActionHead(nnx.Module):
    def __init__(self, shape: ActionHeadShape, *, rngs: nnx.Rngs):
        self.shape = shape
        width = shape.hidden or shape.latent_dim
        self.hidden = nnx.Linear(shape.latent_dim, shape.hidden, rngs=rngs) if shape.hidden else None
        self.out = nnx.Linear(width, shape.action_dim, rngs=rngs)

    def __call__(self, z: Float[Array, "B T1 C Q"]) -> Float[Array, "B T1 A"]:
        x = z.reshape(*z.shape[:2], -1)
        if self.hidden is not None:
            x = jax.nn.gelu(self.hidden(x))
        return self.out(x)


class SupervisedLAM(nnx.Module):
    """The LAM and its action head, trained together; `lam` keeps the LAM's own variable paths below it."""

    def __init__(self, lam: LatentActionModel, head: ActionHead):
        self.lam, self.head = lam, head


def action_loss(
    pred: Float[Array, "B T1 A"], target: Float[Array, "B T1 A"], mask: Float[Array, "B T1"]
) -> Float[Array, ""]:
    """Mean squared error over the valid transitions and all action dimensions (targets normalised: predicting
    the mean scores about 1 per z-scored dimension)."""
    per = ((pred - target) ** 2).mean(-1)
    return jnp.sum(per * mask) / jnp.maximum(mask.sum(), 1.0)
