"""SIMPLER's Bridge metrics, per step, from an `mjx.Data` (reference/anchors.md §8.2).

- moved_correct: the source moved > 3 cm (xy, since settling) and more than the target; moved_wrong: the reverse.
- grasp: both finger pads touch the source (SIMPLER also checks the contact impulse's angle to the opening
  direction; here touching, i.e. a contact of penetration distance <= 0.5 mm, counts).
- consecutive_grasp: grasp held for >= 5 consecutive steps.
- src_on_target: |dxy| <= |target half extents xy| + 3 mm and 0 < dz, dz - h_target - h_source <= 2 cm (6 cm for
  the eggplant, whose target is the basket's floor); for carrot and cube the source must also not touch the table.
- success: src_on_target at this step; the episode's success is its value at the final step.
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
# The basket's support is its floor: reference height 4 cm - 1.2 cm below its centre, zero thickness (SIMPLER uses an
# invisible plane inside the sink basket the same way).
SUPPORT_OFFSET = {"basket": (-0.028, 0.0)}


@dataclass(frozen=True)
class MetricTables:
    geom_object: np.ndarray  # [ngeom] object index of each collision geom, -1 for none
    finger_geoms: np.ndarray  # [2, k] collision geoms of the left and the right finger (pad box + contact spheres)
    table: int
    object_body: np.ndarray
    half_extents: np.ndarray  # [nobj, 3]
    support_offset: np.ndarray  # [nobj] z offset of the surface the source must rest on
    support_half_z: np.ndarray  # [nobj]

    @staticmethod
    def build(m: mujoco.MjModel, geom_object: np.ndarray, object_body: np.ndarray) -> MetricTables:
        half = np.array([o.half_extents for o in OBJECTS], np.float32)
        offset = np.array([SUPPORT_OFFSET.get(o.name, (0.0, 0.0))[0] for o in OBJECTS], np.float32)
        half_z = np.array(
            [SUPPORT_OFFSET.get(o.name, (0.0, h[2]))[1] for o, h in zip(OBJECTS, half, strict=True)], np.float32
        )
        return MetricTables(
            geom_object=geom_object,
            finger_geoms=np.array(
                [[m.geom(g).id for g in (f"{side}_pad", *pad_spheres(side))] for side in ("left", "right")]
            ),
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
    left, right = tables.finger_geoms
    grasp = touching(tables, data, left, src) & touching(tables, data, right, src)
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
