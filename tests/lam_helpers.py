"""Small latent-action-model fixtures: moving-square clips and a LAM training setup on them."""

import jax
import jax.numpy as jnp
import numpy as np
from flax import nnx

from vipra_jax.models.lam import LAMShape, LatentActionModel, LossWeights
from vipra_jax.models.optical_flow import FlowConfig
from vipra_jax.train.lam_objective import make_loss_fn, make_post_update
from vipra_jax.train.optim import OptimConfig, build_optimizer
from vipra_jax.train.state import init_state, make_train_step

SHAPE = LAMShape(image_size=32, patch_size=8, dim=32, heads=2, dim_head=16, code_grid=2)


def moving_squares(n: int, frames: int = 4, size: int = 32, seed: int = 0) -> np.ndarray:
    """uint8 [n, T, size, size, 3]: a coloured square moving by a constant step per frame on a grey background."""
    rng = np.random.default_rng(seed)
    out = np.full((n, frames, size, size, 3), 60, np.uint8)
    for i in range(n):
        x, y = rng.integers(4, size - 12, 2)
        dx, dy = rng.integers(-2, 3, 2)
        colour = rng.integers(120, 255, 3)
        for t in range(frames):
            cx, cy = np.clip([x + dx * t, y + dy * t], 0, size - 8)
            out[i, t, cy : cy + 8, cx : cx + 8] = colour
    return out


def setup(seed: int = 0, lr: float = 3e-3, shape: LAMShape = SHAPE, max_update_step: int = 1200, restart="copy"):
    """(graphdef, state, train_step) for a LAM with L1 only (LPIPS and flow off)."""
    model = LatentActionModel(shape, rngs=nnx.Rngs(seed))
    tx = build_optimizer(OptimConfig(lr=lr, max_grad_norm=1.0), nnx.state(model, nnx.Param))
    graphdef, state = init_state(model, tx, seed)
    step = make_train_step(
        graphdef,
        tx,
        make_loss_fn(LossWeights(lpips=0.0, flow=0.0), FlowConfig(), None),
        make_post_update(0.015, max_update_step, restart),
    )
    return graphdef, state, step


def batch_fn(data: np.ndarray, batch: int):
    def fn(step: int):
        rng = np.random.default_rng([1, step])
        return {"frames": jnp.asarray(data[rng.choice(len(data), batch, replace=False)])}

    return fn


def params_close(a, b, atol=0.0):
    return all(
        np.allclose(np.asarray(x), np.asarray(y), atol=atol, rtol=0)
        for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b), strict=True)
    )
