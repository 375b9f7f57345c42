"""A frozen, weight-free, differentiable optical-flow estimator in JAX, standing in for RAFT.

The official flow-consistency loss runs torchvision's RAFT (frozen) on reconstructed and true frames. RAFT's
weights cannot be had offline (no package ships them, docs/sources.md §6), so this module estimates flow by
coarse-to-fine Horn–Schunck (default) or Lucas–Kanade with iterative warping: no parameters, jittable and
reverse-differentiable, so the loss can push the decoder's frames towards the true motion. Measured on 64x64
synthetic shifts of up to 4 px: see tests/test_flow.py (Horn–Schunck < 0.2 px mean end-point error).
Flow is (u, v) = (dx, dy) in pixels, mapping frame 1 to frame 2: I2(x + flow(x)) ≈ I1(x).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float


@dataclass(frozen=True)
class FlowConfig:
    method: Literal["horn_schunck", "lucas_kanade"] = "horn_schunck"
    levels: int = 3  # pyramid levels (64 px: 64, 32, 16)
    warps: int = 3  # Horn-Schunck: warping passes per level
    iters: int = 30  # Horn-Schunck: Jacobi iterations per warp; Lucas-Kanade: iterations per level
    alpha: float = 0.3  # Horn-Schunck smoothness weight
    sigma: float = 2.0  # Lucas-Kanade Gaussian window


# intensity std each estimator's parameters are tuned for (best end-point error on the synthetic shifts)
CONTRAST = {"horn_schunck": 0.2, "lucas_kanade": 0.05}


def warp(img: Float[Array, "B H W"], flow: Float[Array, "B H W 2"]) -> Float[Array, "B H W"]:
    """Bilinear backward warp with border clamping: out(x) = img(x + flow(x))."""
    b, h, w = img.shape
    yy, xx = jnp.meshgrid(jnp.arange(h, dtype=img.dtype), jnp.arange(w, dtype=img.dtype), indexing="ij")
    x = jnp.clip(xx + flow[..., 0], 0, w - 1)
    y = jnp.clip(yy + flow[..., 1], 0, h - 1)
    x0 = jnp.clip(jnp.floor(x), 0, w - 2)
    y0 = jnp.clip(jnp.floor(y), 0, h - 2)
    wx, wy = x - x0, y - y0
    x0, y0 = x0.astype(jnp.int32), y0.astype(jnp.int32)
    flat = img.reshape(b, -1)

    def at(yi, xi):
        return jnp.take_along_axis(flat, (yi * w + xi).reshape(b, -1), axis=1).reshape(b, h, w)

    top = (1 - wx) * at(y0, x0) + wx * at(y0, x0 + 1)
    bottom = (1 - wx) * at(y0 + 1, x0) + wx * at(y0 + 1, x0 + 1)
    return (1 - wy) * top + wy * bottom


def _sep_conv(img, k):
    r = len(k) // 2
    k = jnp.asarray(k, img.dtype)
    p = jnp.pad(img, ((0, 0), (r, r), (r, r)), mode="edge")[:, None]
    p = jax.lax.conv_general_dilated(p, k[None, None, :, None], (1, 1), "VALID")
    p = jax.lax.conv_general_dilated(p, k[None, None, None, :], (1, 1), "VALID")
    return p[:, 0]


def _gauss(sigma):
    r = int(np.ceil(2.5 * sigma))
    x = np.arange(-r, r + 1)
    k = np.exp(-(x**2) / (2 * sigma**2))
    return k / k.sum()


def _grads(img):
    p = jnp.pad(img, ((0, 0), (1, 1), (1, 1)), mode="edge")
    return (p[:, 1:-1, 2:] - p[:, 1:-1, :-2]) * 0.5, (p[:, 2:, 1:-1] - p[:, :-2, 1:-1]) * 0.5


def _down(img):
    img = _sep_conv(img, np.array([1, 4, 6, 4, 1.0]) / 16)
    b, h, w = img.shape
    return img.reshape(b, h // 2, 2, w // 2, 2).mean((2, 4))


def _up_flow(f):
    b, h, w, _ = f.shape
    return 2.0 * jax.image.resize(f, (b, 2 * h, 2 * w, 2), "bilinear")


def _derivatives(i1, i2, flow):
    i2w = warp(i2, flow)
    ix1, iy1 = _grads(i1)
    ix2, iy2 = _grads(i2w)
    return 0.5 * (ix1 + ix2), 0.5 * (iy1 + iy2), i2w - i1


def _lucas_kanade_level(i1, i2, flow, cfg: FlowConfig, eps=1e-3):
    w = _gauss(cfg.sigma)

    def body(_, flow):
        ix, iy, it = _derivatives(i1, i2, flow)
        a = _sep_conv(ix * ix, w) + eps
        b = _sep_conv(ix * iy, w)
        c = _sep_conv(iy * iy, w) + eps
        bx, by = _sep_conv(ix * it, w), _sep_conv(iy * it, w)
        det = a * c - b * b
        return flow + jnp.stack([-(c * bx - b * by) / det, -(a * by - b * bx) / det], -1)

    return jax.lax.fori_loop(0, cfg.iters, body, flow)


_HS_AVERAGE = np.array([[1 / 12, 1 / 6, 1 / 12], [1 / 6, 0.0, 1 / 6], [1 / 12, 1 / 6, 1 / 12]])


def _horn_schunck_level(i1, i2, flow, cfg: FlowConfig):
    kernel = jnp.asarray(_HS_AVERAGE, i1.dtype)[None, None]

    def local_mean(u):
        p = jnp.pad(u, ((0, 0), (1, 1), (1, 1)), mode="edge")[:, None]
        return jax.lax.conv_general_dilated(p, kernel, (1, 1), "VALID")[:, 0]

    def outer(_, flow):
        ix, iy, it = _derivatives(i1, i2, flow)
        u0, v0 = flow[..., 0], flow[..., 1]
        denom = cfg.alpha**2 + ix**2 + iy**2

        def inner(_, duv):
            du, dv = duv
            mu, mv = local_mean(u0 + du) - u0, local_mean(v0 + dv) - v0
            t = (ix * mu + iy * mv + it) / denom
            return mu - ix * t, mv - iy * t

        du, dv = jax.lax.fori_loop(0, cfg.iters, inner, (jnp.zeros_like(u0), jnp.zeros_like(v0)))
        return flow + jnp.stack([du, dv], -1)

    return jax.lax.fori_loop(0, cfg.warps, outer, flow)


def estimate_flow(
    i1: Float[Array, "B H W"], i2: Float[Array, "B H W"], cfg: FlowConfig = FlowConfig()
) -> Float[Array, "B H W 2"]:
    """Dense flow from grey images `i1` to `i2` (any intensity scale; H, W divisible by 2**(levels-1))."""
    h, w = i1.shape[1:]
    if h % 2 ** (cfg.levels - 1) or w % 2 ** (cfg.levels - 1):
        raise ValueError(f"flow: image size {h}x{w} must be divisible by 2**(levels-1) = {2 ** (cfg.levels - 1)}")
    level = _horn_schunck_level if cfg.method == "horn_schunck" else _lucas_kanade_level
    # Contrast normalisation per pair: the smoothness weight (alpha) and the LK damping act against the squared
    # image gradients, so without it a low-contrast scene would get a different (over-smoothed) estimator.
    pair = jnp.concatenate([i1, i2], axis=1)
    scale = CONTRAST[cfg.method] / (pair.std(axis=(1, 2), keepdims=True) + 1e-4)
    i1 = (i1 - pair.mean(axis=(1, 2), keepdims=True)) * scale
    i2 = (i2 - pair.mean(axis=(1, 2), keepdims=True)) * scale
    p1, p2 = [i1], [i2]
    for _ in range(cfg.levels - 1):
        p1.append(_down(p1[-1]))
        p2.append(_down(p2[-1]))
    b, hh, ww = p1[-1].shape
    flow = jnp.zeros((b, hh, ww, 2), i1.dtype)
    for lvl in reversed(range(cfg.levels)):
        if lvl != cfg.levels - 1:
            flow = _up_flow(flow)
        flow = level(p1[lvl], p2[lvl], flow, cfg)
    return flow


def grey(frames: Float[Array, "... H W 3"]) -> Float[Array, "... H W"]:
    return frames @ jnp.asarray([0.299, 0.587, 0.114], frames.dtype)


def flow_consistency_loss(
    pred: Float[Array, "B T H W 3"],
    true: Float[Array, "B T H W 3"],
    mask: Float[Array, "B T"] | None = None,
    cfg: FlowConfig = FlowConfig(),
) -> Float[Array, ""]:
    """0.5 (L1 of forward flows + L1 of backward flows) between consecutive predicted and true frames.

    Frames in [0, 1]; the true side carries no gradient. A pair counts where both its frames are valid (`mask`).
    Needs T >= 2.
    """
    b, t, h, w, _ = pred.shape
    if t < 2:
        raise ValueError(f"flow loss: needs at least 2 frames per clip, got {t}")
    gp, gt = grey(pred), jax.lax.stop_gradient(grey(true))
    a_p, b_p = gp[:, :-1].reshape(-1, h, w), gp[:, 1:].reshape(-1, h, w)
    a_t, b_t = gt[:, :-1].reshape(-1, h, w), gt[:, 1:].reshape(-1, h, w)
    fwd = jnp.abs(estimate_flow(a_p, b_p, cfg) - jax.lax.stop_gradient(estimate_flow(a_t, b_t, cfg)))
    bwd = jnp.abs(estimate_flow(b_p, a_p, cfg) - jax.lax.stop_gradient(estimate_flow(b_t, a_t, cfg)))
    per_pair = 0.5 * (fwd.mean((1, 2, 3)) + bwd.mean((1, 2, 3))).reshape(b, t - 1)
    valid = jnp.ones((b, t - 1)) if mask is None else mask[:, :-1] * mask[:, 1:]
    return jnp.sum(per_pair * valid) / jnp.maximum(valid.sum(), 1.0)
