import jax
import jax.numpy as jnp
import numpy as np
import pytest

from vipra_jax.models.optical_flow import FlowConfig, estimate_flow, flow_consistency_loss, warp


def _sinusoids(key, b=8, size=64, max_shift=4.0, k=40):
    """I1 = sum of random sinusoids in [0, 1]; I2(x) = I1(x - d): the true flow I1 -> I2 is d, subpixel."""
    k1, k2, k3, k4 = jax.random.split(key, 4)
    lam = jax.random.uniform(k1, (b, k), minval=6.0, maxval=24.0)
    th = jax.random.uniform(k2, (b, k), maxval=2 * np.pi)
    ph = jax.random.uniform(k3, (b, k), maxval=2 * np.pi)
    d = jax.random.uniform(k4, (b, 2), minval=-max_shift, maxval=max_shift)
    fx, fy = jnp.cos(th) * 2 * np.pi / lam, jnp.sin(th) * 2 * np.pi / lam
    yy, xx = jnp.meshgrid(jnp.arange(size, dtype=jnp.float32), jnp.arange(size, dtype=jnp.float32), indexing="ij")

    def img(sx, sy):
        arg = fx[..., None, None] * (xx - sx[:, None, None, None]) + fy[..., None, None] * (
            yy - sy[:, None, None, None]
        )
        return 0.5 + 0.4 * jnp.sin(arg + ph[..., None, None]).mean(1)

    z = jnp.zeros(b)
    return img(z, z), img(d[:, 0], d[:, 1]), d


@pytest.mark.parametrize(("method", "tol"), [("horn_schunck", 0.2), ("lucas_kanade", 0.6)])
def test_flow_recovers_known_subpixel_shifts(method, tol):
    i1, i2, d = _sinusoids(jax.random.PRNGKey(0))
    flow = jax.jit(lambda a, b: estimate_flow(a, b, FlowConfig(method=method)))(i1, i2)
    epe = jnp.linalg.norm(flow - d[:, None, None], axis=-1)[:, 8:-8, 8:-8].mean()
    zero = jnp.linalg.norm(d, axis=-1).mean()
    assert float(epe) < tol < float(zero)  # Horn-Schunck: < 0.2 px at 64x64, as the issue asks
    # the estimate aligns the frames: warping frame 2 by it gives back frame 1
    err = jnp.abs(warp(i2, flow) - i1)[:, 8:-8, 8:-8].mean()
    assert float(err) < 0.25 * float(jnp.abs(i2 - i1)[:, 8:-8, 8:-8].mean())


def test_flow_consistency_is_zero_on_truth_and_differentiable():
    i1, i2, _ = _sinusoids(jax.random.PRNGKey(1), b=2, size=32, max_shift=2.0)
    clip = jnp.stack([i1, i2, i1], 1)[..., None].repeat(3, -1)  # [B, 3, H, W, 3]
    cfg = FlowConfig(levels=2, warps=1, iters=10)
    assert float(flow_consistency_loss(clip, clip, cfg=cfg)) == 0.0
    still = jnp.repeat(clip[:, :1], 3, axis=1)  # predicting no motion where the truth moves costs
    loss, grad = jax.value_and_grad(lambda p: flow_consistency_loss(p, clip, cfg=cfg))(still)
    assert float(loss) > 0.3
    assert bool(jnp.isfinite(grad).all()) and float(jnp.abs(grad).sum()) > 0
