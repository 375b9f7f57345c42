"""SIMPLER's Bridge metrics, per step, from an `mjx.Data` (docs/differences.md says where they differ).

- moved_correct: the source moved > 3 cm (xy, since settling) and more than the target; moved_wrong: the reverse.
  Both are per step; an episode's value is its last step's (SIMPLER overwrites them every step).
- grasp: SIMPLER's WidowX `check_grasp`: for each finger, the total force the source exerts on it through their
  contacts is at least GRASP_MIN_FORCE and within GRASP_MAX_ANGLE of that finger's opening direction (the object
  pushes a closing finger back open); grasp iff both fingers pass. A finger merely touching, or pressing on the
  object with its tip, is no grasp.
- consecutive_grasp: grasp held for >= 5 consecutive steps.
- src_on_target: |dxy| <= |target half extents xy| + 3 mm and 0 < dz, dz - h_target - h_source <= 2 cm (6 cm for
  the eggplant, whose target is the basket's floor: `ObjectSpec.support`); where the task says
  `source_clear_of_table` (carrot, cube) the source must also not touch the table.
- success: src_on_target at this step; the episode's success is its value at the final step.

The closed loop's funnel adds two per-step tests (`funnel_step`; `evals.scoring.funnel` chains them per episode):
- reach: the TCP within `reach_distance` of the source's centre of mass (3 cm by default: the expert closes with
  its TCP at most ~2.2 cm above a flat object's centre, and a hover 10 cm above is no reach);
- lift: grasp (check_grasp) at this step and the source's centre `lift_height` above where it settled (2 cm).
"""

from __future__ import annotations

from dataclasses import dataclass

import jax.numpy as jnp
import mujoco
import numpy as np
from jaxtyping import Array, Float, Int
from mujoco import mjx

from vipra_jax.envs import tasks as T
from vipra_jax.envs.scene import OBJECTS, pad_spheres

MOVE_THRESHOLD = 0.03
CONSECUTIVE_GRASP = 5
CONTACT_DIST = 5e-4
# SIMPLER's check_grasp thresholds: impulse >= 1e-6 N s per physics step of 2 ms (500 Hz), i.e. a force of 5e-4 N,
# and at most 60 degrees between a finger's contact impulse and its opening direction.
GRASP_MIN_FORCE = 1e-6 * 500.0
GRASP_MAX_ANGLE = 60.0


@dataclass(frozen=True)
class MetricTables:
    geom_object: np.ndarray  # [ngeom] object index of each collision geom, -1 for none
    finger_geoms: np.ndarray  # [2, k] collision geoms of the left and the right finger (pad box + contact spheres)
    finger_bodies: np.ndarray  # [2] left and right finger bodies; each opens along its +y (left) / -y (right) axis
    pyramidal: bool  # the model's friction cone, which sets how constraint forces map back to contact forces
    table: int
    object_body: np.ndarray
    half_extents: np.ndarray  # [nobj, 3]
    support_offset: np.ndarray  # [nobj] z offset of the surface the source must rest on
    support_half_z: np.ndarray  # [nobj]

    @staticmethod
    def build(m: mujoco.MjModel, geom_object: np.ndarray, object_body: np.ndarray) -> MetricTables:
        half = np.array([o.half_extents for o in OBJECTS], np.float32)
        # a target's support surface: its top face, or the one its spec names (a tray's floor: `ObjectSpec.support`)
        offset = np.array([(o.support or (0.0, 0.0))[0] for o in OBJECTS], np.float32)
        half_z = np.array([(o.support or (0.0, h[2]))[1] for o, h in zip(OBJECTS, half, strict=True)], np.float32)
        return MetricTables(
            geom_object=geom_object,
            finger_geoms=np.array(
                [[m.geom(g).id for g in (f"{side}_pad", *pad_spheres(side))] for side in ("left", "right")]
            ),
            finger_bodies=np.array([m.body(f"{side}_finger_link").id for side in ("left", "right")]),
            pyramidal=int(m.opt.cone) == int(mujoco.mjtCone.mjCONE_PYRAMIDAL),
            table=m.geom("table").id,
            object_body=np.asarray(object_body),
            half_extents=half,
            support_offset=offset,
            support_half_z=half_z,
        )


def contacts(data) -> tuple[Int[Array, "ncon 2"], Float[Array, " ncon"]]:
    """(geom pairs, signed distances) of the contacts of an `mjx.Data` or of a `native.NativeData`."""
    if isinstance(data, mjx.Data):
        c = data._impl.contact  # MJX 3.17 keeps contacts in the implementation data
        return c.geom, c.dist
    return data.contact_geom, data.contact_dist


def touching(tables: MetricTables, data: mjx.Data, geoms, obj: Int[Array, ""]) -> Array:
    """Whether any of the collision geoms `geoms` (an id or ids) touches any collision geom of object `obj`."""
    geom, dist = contacts(data)
    owner = jnp.asarray(tables.geom_object)
    g1, g2 = geom[:, 0], geom[:, 1]
    geoms = jnp.atleast_1d(jnp.asarray(geoms))
    in1, in2 = jnp.isin(g1, geoms), jnp.isin(g2, geoms)
    close = dist <= CONTACT_DIST
    hit = (in1 & (owner[g2] == obj)) | (in2 & (owner[g1] == obj))
    return jnp.any(close & hit)


def contact_forces(data: mjx.Data, pyramidal: bool) -> Float[Array, "ncon 3"]:
    """World-frame force of every contact on its second geom (the first gets its negative), as mj_contactForce.

    MJX keeps each contact's constraint rows at a fixed address (`contact.efc_address`, `contact.dim` are static
    numpy arrays), so this is a gather per contact dimension. A contact out of reach has zero force.
    """
    c = data._impl.contact  # MJX 3.17 keeps contacts and constraint forces in the implementation data
    efc = data._impl.efc_force
    local = jnp.zeros((c.dist.shape[0], 3), efc.dtype)  # normal, tangent 1, tangent 2 in the contact frame
    for dim in np.unique(c.dim):
        idx = np.flatnonzero((c.dim == dim) & (c.efc_address >= 0))
        if idx.size == 0:
            continue
        adr = c.efc_address[idx]
        if dim == 1:
            f = jnp.zeros((idx.size, 3), efc.dtype).at[:, 0].set(efc[adr])
        elif pyramidal:  # 2 (dim - 1) edge forces: normal = their sum, tangent i = (edge 2i - edge 2i+1) * mu_i
            edges = efc[adr[:, None] + np.arange(2 * (dim - 1))[None]]
            tangent = (edges[:, 0:4:2] - edges[:, 1:4:2]) * c.friction[idx, :2]
            f = jnp.concatenate([edges.sum(1, keepdims=True), tangent], axis=1)
        else:  # elliptic: the rows are the force in the contact frame
            f = efc[adr[:, None] + np.arange(3)[None]]
        local = local.at[idx].set(f)
    return jnp.einsum("ci,cij->cj", local, c.frame)  # frame rows: normal (geom1 -> geom2), tangents


def finger_forces(tables: MetricTables, data: mjx.Data, obj: Int[Array, ""]) -> Float[Array, "2 3"]:
    """Total force that object `obj` exerts on the left and on the right finger through their contacts."""
    c = data._impl.contact
    force = contact_forces(data, tables.pyramidal)
    owner = jnp.asarray(tables.geom_object)
    g1, g2 = c.geom[:, 0], c.geom[:, 1]
    out = []
    for side in range(2):
        geoms = jnp.asarray(tables.finger_geoms[side])
        finger_first = jnp.isin(g1, geoms) & (owner[g2] == obj)  # the finger is geom1: it gets -force
        finger_second = jnp.isin(g2, geoms) & (owner[g1] == obj)
        sign = finger_second.astype(force.dtype) - finger_first.astype(force.dtype)
        out.append(jnp.sum(sign[:, None] * force, axis=0))
    return jnp.stack(out)


def grasping(tables: MetricTables, data: mjx.Data, obj: Int[Array, ""]) -> Array:
    """SIMPLER's check_grasp: both fingers pushed open by `obj` with enough force, within the angle.

    The native backend's state carries no constraint forces, so there grasp is the contact test (both pads within
    CONTACT_DIST of the source): on the scripted expert's episodes the two agree on 4319 of 4320 steps
    (docs/differences.md).
    """
    if not isinstance(data, mjx.Data):
        left, right = tables.finger_geoms
        return touching(tables, data, left, obj) & touching(tables, data, right, obj)
    force = finger_forces(tables, data, obj)
    axis_y = data.xmat[jnp.asarray(tables.finger_bodies)][:, :, 1]  # each finger body's y axis in the world
    opening = axis_y * jnp.array([1.0, -1.0])[:, None]
    norm = jnp.linalg.norm(force, axis=-1)
    cos = jnp.sum(force * opening, axis=-1) / jnp.maximum(norm, 1e-12)
    ok = (norm >= GRASP_MIN_FORCE) & (cos >= np.cos(np.deg2rad(GRASP_MAX_ANGLE)))
    return jnp.all(ok)


def step_metrics(
    tables: MetricTables,
    data: mjx.Data,
    layout: T.Layout,
    settled: Float[Array, "nobj 3"],
    grasp_run: Int[Array, ""],
) -> dict[str, Array]:
    src, tgt = jnp.asarray(T.SOURCE)[layout.task], jnp.asarray(T.TARGET)[layout.task]
    pos = data.xpos[jnp.asarray(tables.object_body)]
    moved = jnp.linalg.norm(pos[:, :2] - settled[:, :2], axis=-1)
    moved_correct = (moved[src] > MOVE_THRESHOLD) & (moved[src] > moved[tgt])
    moved_wrong = (moved[tgt] > MOVE_THRESHOLD) & (moved[tgt] > moved[src])
    grasp = grasping(tables, data, src)
    run = jnp.where(grasp, grasp_run + 1, 0)
    half = jnp.asarray(tables.half_extents)
    dxy = jnp.linalg.norm(pos[src, :2] - pos[tgt, :2])
    xy_ok = dxy <= jnp.linalg.norm(half[tgt, :2]) + 0.003
    dz = pos[src, 2] - (pos[tgt, 2] + jnp.asarray(tables.support_offset)[tgt])
    z_ok = (dz > 0) & (
        dz - jnp.asarray(tables.support_half_z)[tgt] - half[src, 2] <= jnp.asarray(T.Z_TOLERANCE)[layout.task]
    )
    on_table = touching(tables, data, tables.table, src)
    clear = ~(jnp.asarray(T.SOURCE_CLEAR)[layout.task] & on_table)
    on_target = xy_ok & z_ok & clear
    f = jnp.float32
    return {
        "success": on_target.astype(f),
        "src_on_target": (xy_ok & z_ok).astype(f),
        "grasp": grasp.astype(f),
        "consecutive_grasp": (run >= CONSECUTIVE_GRASP).astype(f),
        "moved_correct": moved_correct.astype(f),
        "moved_wrong": moved_wrong.astype(f),
        "grasp_run": run.astype(jnp.int32),
    }


def funnel_step(
    tables: MetricTables,
    data: mjx.Data,
    layout: T.Layout,
    settled: Float[Array, "nobj 3"],
    grasp: Float[Array, ""],
    tcp: Float[Array, "3"],
    reach_distance: float,
    lift_height: float,
) -> dict[str, Array]:
    """The funnel's per-step tests (module docstring): `reach` and `lift`, as 0/1 floats (`grasp`: this step's)."""
    body = jnp.asarray(tables.object_body)[jnp.asarray(T.SOURCE)[layout.task]]
    com = data.xipos[body]
    reach = jnp.linalg.norm(com - tcp) <= reach_distance
    lift = (grasp > 0) & (data.xpos[body, 2] - settled[jnp.asarray(T.SOURCE)[layout.task], 2] >= lift_height)
    return {"reach": reach.astype(jnp.float32), "lift": lift.astype(jnp.float32)}
