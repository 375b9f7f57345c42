"""A batched pure-JAX ray caster over MuJoCo primitive geoms: the one renderer for data and evaluation.

It runs inside the same jit as the physics, on CPU and GPU alike, so training pictures and test pictures come from
the same code. One primary ray per pixel against every visible geom (analytic plane, sphere, capsule, cylinder,
box and ellipsoid tests in each geom's frame), Lambert + ambient shading from one directional light, optional hard
shadows (one shadow ray per pixel), plus depth and a geom-id segmentation.

Limits: primitives only (no meshes, no textures), no anti-aliasing, no reflections or soft shadows, a pinhole
camera; cost is linear in pixels x visible geoms. Colours, light and camera are inputs, so randomised variants
change them per world without recompiling.
"""

from __future__ import annotations

from dataclasses import dataclass

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
from jaxtyping import Array, Float, Int, UInt8

INF = 1e10
_PLANE, _SPHERE, _CAPSULE, _ELLIPSOID, _CYLINDER, _BOX = (
    int(mujoco.mjtGeom.mjGEOM_PLANE),
    int(mujoco.mjtGeom.mjGEOM_SPHERE),
    int(mujoco.mjtGeom.mjGEOM_CAPSULE),
    int(mujoco.mjtGeom.mjGEOM_ELLIPSOID),
    int(mujoco.mjtGeom.mjGEOM_CYLINDER),
    int(mujoco.mjtGeom.mjGEOM_BOX),
)
BACKGROUND = (0.62, 0.66, 0.70)


def _nonzero(x, eps=1e-9):
    return jnp.where(jnp.abs(x) < eps, jnp.where(x >= 0, eps, -eps), x)


def _hit_sphere(o, d, r):
    b = jnp.sum(o * d, -1)
    c = jnp.sum(o * o, -1) - r * r
    disc = b * b - c
    t = -b - jnp.sqrt(jnp.maximum(disc, 0.0))
    return jnp.where((disc >= 0) & (t > 0), t, INF)


def _plane(o, d, s):  # o (g,3) ray origin in the geom frame; d (g,P,3); s (g,3) sizes
    t = -o[:, None, 2] / _nonzero(d[..., 2])
    p = o[:, None, :] + t[..., None] * d
    inside = ((s[:, None, 0] <= 0) | (jnp.abs(p[..., 0]) <= s[:, None, 0])) & (
        (s[:, None, 1] <= 0) | (jnp.abs(p[..., 1]) <= s[:, None, 1])
    )
    hit = (t > 0) & inside & (o[:, None, 2] > 0)  # planes are one-sided: seen from above
    return jnp.where(hit, t, INF), jnp.broadcast_to(jnp.array([0.0, 0.0, 1.0]), d.shape)


def _sphere(o, d, s):
    t = _hit_sphere(o[:, None, :], d, s[:, None, 0])
    p = o[:, None, :] + jnp.minimum(t, 10.0)[..., None] * d
    return t, p / s[:, None, 0:1]


def _ellipsoid(o, d, s):
    inv = 1.0 / s[:, None, :]
    os_, ds = o[:, None, :] * inv, d * inv
    a, b, c = jnp.sum(ds * ds, -1), jnp.sum(os_ * ds, -1), jnp.sum(os_ * os_, -1) - 1
    disc = b * b - a * c
    t = (-b - jnp.sqrt(jnp.maximum(disc, 0.0))) / a
    t = jnp.where((disc >= 0) & (t > 0), t, INF)
    n = (o[:, None, :] + jnp.minimum(t, 10.0)[..., None] * d) * inv * inv
    return t, n / jnp.linalg.norm(n, axis=-1, keepdims=True)


def _tube(o, d, r, h):  # the lateral surface of a z-aligned cylinder of radius r, half height h
    ox, oy, oz = o[:, None, 0], o[:, None, 1], o[:, None, 2]
    dx, dy, dz = d[..., 0], d[..., 1], d[..., 2]
    a = _nonzero(dx * dx + dy * dy)
    b = ox * dx + oy * dy
    c = ox * ox + oy * oy - r * r
    disc = b * b - a * c
    t = (-b - jnp.sqrt(jnp.maximum(disc, 0.0))) / a
    ok = (disc >= 0) & (t > 0) & (jnp.abs(oz + t * dz) <= h)
    t = jnp.where(ok, t, INF)
    n = jnp.stack([ox + t * dx, oy + t * dy, jnp.zeros_like(t)], -1)
    return t, n / jnp.maximum(jnp.linalg.norm(n, axis=-1, keepdims=True), 1e-9)


def _nearest(ts, ns):
    ts, ns = jnp.stack(ts), jnp.stack(ns)
    k = jnp.argmin(ts, 0)
    return jnp.min(ts, 0), jnp.take_along_axis(ns, k[None, ..., None], 0)[0]


def _capsule(o, d, s):
    r, h = s[:, None, 0], s[:, None, 1]
    t0, n0 = _tube(o, d, r, h)
    ts, ns = [t0], [n0]
    for sign in (1.0, -1.0):
        oc = o - jnp.stack([jnp.zeros_like(s[:, 0]), jnp.zeros_like(s[:, 0]), sign * s[:, 1]], -1)
        t = _hit_sphere(oc[:, None, :], d, r)
        ts.append(t)
        ns.append((oc[:, None, :] + jnp.minimum(t, 10.0)[..., None] * d) / r[..., None])
    return _nearest(ts, ns)


def _cylinder(o, d, s):
    r, h = s[:, None, 0], s[:, None, 1]
    t0, n0 = _tube(o, d, r, h)
    ts, ns = [t0], [n0]
    dz = _nonzero(d[..., 2])
    for sign in (1.0, -1.0):
        t = (sign * h - o[:, None, 2]) / dz
        px, py = o[:, None, 0] + t * d[..., 0], o[:, None, 1] + t * d[..., 1]
        ok = (t > 0) & (px * px + py * py <= r * r) & (sign * o[:, None, 2] > h)
        ts.append(jnp.where(ok, t, INF))
        ns.append(jnp.broadcast_to(jnp.array([0.0, 0.0, sign]), d.shape))
    return _nearest(ts, ns)


def _box(o, d, s):
    dd = _nonzero(d)
    t1 = (-s[:, None, :] - o[:, None, :]) / dd
    t2 = (s[:, None, :] - o[:, None, :]) / dd
    tlo, thi = jnp.minimum(t1, t2), jnp.maximum(t1, t2)
    tmin, tmax = jnp.max(tlo, -1), jnp.min(thi, -1)
    hit = (tmax >= tmin) & (tmin > 0)
    n = -jnp.sign(d) * jax.nn.one_hot(jnp.argmax(tlo, -1), 3)
    return jnp.where(hit, tmin, INF), n


_INTERSECT = {
    _PLANE: _plane,
    _SPHERE: _sphere,
    _CAPSULE: _capsule,
    _ELLIPSOID: _ellipsoid,
    _CYLINDER: _cylinder,
    _BOX: _box,
}


@dataclass(frozen=True)
class Camera:
    """A pinhole camera: position, the point it looks at, vertical field of view (degrees)."""

    pos: Float[Array, "3"]
    target: Float[Array, "3"]
    fovy: float | Float[Array, ""]


def look_at(pos: Float[Array, "3"], target: Float[Array, "3"]) -> Float[Array, "3 3"]:
    """Camera-to-world rotation; columns are the camera's x (right), y (up) and z (backwards) axes."""
    forward = (target - pos) / jnp.linalg.norm(target - pos)
    x = jnp.cross(forward, jnp.array([0.0, 0.0, 1.0]))
    x = x / jnp.linalg.norm(x)
    y = jnp.cross(x, forward)
    return jnp.stack([x, y, -forward], axis=1)


class RayCaster:
    """Renders the visible geoms of one MuJoCo model at a fixed resolution.

    Static data (which geoms, their types and sizes) comes from the model once; per-call data (geom poses, colours,
    camera, light) are arrays, so `render` can be vmapped over worlds inside a jitted step.
    """

    def __init__(
        self, model: mujoco.MjModel, height: int, width: int, groups=(0, 2), shadows: bool = False, ambient: float = 0.4
    ):
        self.height, self.width, self.shadows, self.ambient = height, width, shadows, ambient
        rgba = model.geom_rgba.copy()
        visible = np.isin(model.geom_group, groups) & (rgba[:, 3] > 0)
        self.by_type = {t: np.where(visible & (model.geom_type == t))[0] for t in _INTERSECT}
        self.by_type = {t: idx for t, idx in self.by_type.items() if len(idx)}
        unsupported = np.where(visible & ~np.isin(model.geom_type, list(_INTERSECT)))[0]
        if len(unsupported):
            raise ValueError(f"RayCaster: geoms {unsupported.tolist()} have types the ray caster cannot draw")
        self.geom_ids = np.concatenate(list(self.by_type.values()))  # stacking order of the intersection tests
        self.size = jnp.asarray(model.geom_size)
        self.default_rgb = jnp.asarray(rgba[:, :3], jnp.float32)
        j, i = np.meshgrid(np.arange(width), np.arange(height))
        u = (2 * (j + 0.5) / width - 1) * width / height
        v = 1 - 2 * (i + 0.5) / height
        self._uv = jnp.asarray(np.stack([u, v], -1).reshape(-1, 2), jnp.float32)

    def _intersect(self, origin, dirs, xpos, xmat):
        """origin (3,), dirs (P,3) -> distance (G,P) and world normal (G,P,3) for every visible geom."""
        ts, ns = [], []
        for gtype, idx in self.by_type.items():
            p, rot, s = xpos[idx], xmat[idx], self.size[idx]
            o_local = jnp.einsum("gji,gj->gi", rot, origin[None] - p)
            d_local = jnp.einsum("gji,pj->gpi", rot, dirs)
            t, n = _INTERSECT[gtype](o_local, d_local, s)
            ts.append(t)
            ns.append(jnp.einsum("gij,gpj->gpi", rot, n))
        return jnp.concatenate(ts), jnp.concatenate(ns)

    def render(
        self,
        geom_xpos: Float[Array, "ngeom 3"],
        geom_xmat: Float[Array, "ngeom 3 3"],
        camera: Camera,
        light_dir: Float[Array, "3"] | None = None,
        geom_rgb: Float[Array, "ngeom 3"] | None = None,
        geom_visible: Array | None = None,
    ) -> tuple[UInt8[Array, "H W 3"], Float[Array, "H W"], Int[Array, "H W"]]:
        """RGB (uint8), depth along the ray (m, 0 for background) and segmentation (geom id, -1 background)."""
        rgb_table = (self.default_rgb if geom_rgb is None else geom_rgb)[self.geom_ids]
        rot = look_at(camera.pos, camera.target)
        tan = jnp.tan(jnp.deg2rad(camera.fovy) / 2)
        d_cam = jnp.concatenate([self._uv * tan, -jnp.ones((self._uv.shape[0], 1))], -1)
        d_cam = d_cam / jnp.linalg.norm(d_cam, axis=-1, keepdims=True)
        dirs = d_cam @ rot.T
        t, n = self._intersect(camera.pos, dirs, geom_xpos, geom_xmat)
        if geom_visible is not None:  # per-call hiding (e.g. the arm of the floating-hand embodiment)
            t = jnp.where(jnp.asarray(geom_visible)[self.geom_ids][:, None], t, INF)
        k, tmin = jnp.argmin(t, 0), jnp.min(t, 0)
        hit = tmin < INF / 2
        normal = jnp.take_along_axis(n, k[None, :, None], 0)[0]
        normal = jnp.where(jnp.sum(normal * dirs, -1, keepdims=True) > 0, -normal, normal)
        light_dir = jnp.array([0.3, 0.2, -1.0]) if light_dir is None else light_dir
        to_light = -light_dir / jnp.linalg.norm(light_dir)
        lambert = jnp.clip(jnp.sum(normal * to_light, -1), 0.0, 1.0)
        if self.shadows:
            points = camera.pos + tmin[:, None] * dirs + 1e-3 * normal
            shadow_t = jax.vmap(lambda pt: jnp.min(self._intersect(pt, to_light[None], geom_xpos, geom_xmat)[0]))(
                points
            )
            lambert = jnp.where(shadow_t < INF / 2, 0.0, lambert)
        colour = rgb_table[k] * (self.ambient + (1 - self.ambient) * lambert)[:, None]
        colour = jnp.where(hit[:, None], colour, jnp.asarray(BACKGROUND))
        image = (jnp.clip(colour, 0, 1) * 255 + 0.5).astype(jnp.uint8).reshape(self.height, self.width, 3)
        depth = jnp.where(hit, tmin, 0.0).reshape(self.height, self.width)
        seg = jnp.where(hit, jnp.asarray(self.geom_ids)[k], -1).reshape(self.height, self.width)
        return image, depth, seg
