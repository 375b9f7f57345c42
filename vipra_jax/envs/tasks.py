"""The Bridge tasks of the registry (`vipra_jax/registry/tasks.py`) as arrays: 24-episode grids, randomised and
held-out variants.

Positions are in the robot's frame (base at the origin, facing +x). SIMPLER's Bridge robot stands at (0.147, 0.028)
facing -x in its world, so a SIMPLER world point (x, y) is (0.147 - x, 0.028 - y) here and yaws gain pi
(docs/sources.md §3). The eggplant task uses SIMPLER's sink setup (robot at (0.127, 0.06)).

Variants (`variant` argument):
  0 GRID       SIMPLER's 24 episodes per task, nominal colours, light and camera.
  1 RANDOM     training distribution: positions and yaws anywhere in the workspace, colour tint within +-12 %,
               light elevation 50-80 deg, camera jitter under 2 cm.
  2 HELD_OUT   never used for training data: tint 15-25 %, light elevation 30-45 deg, camera jitter 3-5 cm.
               Positions and yaws come from the same draws as RANDOM, so one key gives the same physical episode
               in both variants and only its look changes: the gap between the two isolates the visual shift.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct
from jaxtyping import Array, Float, Int

from vipra_jax.envs.scene import CAMERA_POS, CAMERA_TARGET, OBJECT_INDEX, OBJECTS
from vipra_jax.registry import tasks as R

GRID, RANDOM, HELD_OUT = 0, 1, 2
VARIANTS = {"grid": GRID, "random": RANDOM, "held_out": HELD_OUT}
EPISODES_PER_GRID = 24


TASKS = R.TASKS
TASK_INDEX = {t.name: i for i, t in enumerate(TASKS)}


def scene_objects(tasks: tuple[str, ...] | None) -> tuple[str, ...]:
    """Names of the objects a scene for `tasks` holds (every object for None), in OBJECTS order."""
    used = (
        {o.name for o in OBJECTS}
        if tasks is None
        else {n for t in tasks for n in (TASKS[TASK_INDEX[t]].source, TASKS[TASK_INDEX[t]].target)}
    )
    return tuple(o.name for o in OBJECTS if o.name in used)


MAX_STEPS = max(t.max_steps for t in TASKS)


def to_robot_frame(x: float, y: float, robot_xy=(0.147, 0.028)) -> tuple[float, float]:
    return robot_xy[0] - x, robot_xy[1] - y


def _corner_pairs(center, half_edge):
    cx, cy = center
    corners = [
        (cx - half_edge, cy - half_edge),
        (cx - half_edge, cy + half_edge),
        (cx + half_edge, cy + half_edge),
        (cx + half_edge, cy - half_edge),
    ]
    return [(corners[i], corners[j]) for i in range(4) for j in range(4) if i != j]


def _grid(task: R.TaskSpec) -> np.ndarray:
    """[24, 6]: source (x, y, yaw), target (x, y, yaw) of the task's SIMPLER episode grid (episode id order kept)."""
    rows = []
    grid = task.grid
    if isinstance(grid, R.CornerGrid):
        pairs = [p for half_edge in grid.half_edges for p in _corner_pairs(grid.center, half_edge)]
        yaws = list(grid.yaws)
        # SIMPLER: xy = xy_configs[(id mod N) // n_quat], quat = quat_configs[id mod n_quat]
        for episode in range(EPISODES_PER_GRID):
            (sx, sy), (tx, ty) = pairs[(episode % (len(pairs) * len(yaws))) // len(yaws)]
            yaw = yaws[episode % len(yaws)]
            sx, sy = to_robot_frame(sx, sy, grid.robot_xy)
            tx, ty = to_robot_frame(tx, ty, grid.robot_xy)
            rows.append([sx, sy, yaw + np.pi, tx, ty, 0.0])
    else:  # a grid of source points (the eggplant's sink setup: 2x4 points x 3 yaws), the target fixed
        (cx, cy), robot, yaws = grid.source_center, grid.robot_xy, grid.yaws
        sources = [(cx + dx, cy + dy) for dx in grid.source_dx for dy in grid.source_dy]
        bx, by = to_robot_frame(*grid.target, robot)
        for episode in range(EPISODES_PER_GRID):
            sx, sy = to_robot_frame(*sources[episode // len(yaws)], robot)
            rows.append([sx, sy, yaws[episode % len(yaws)] + np.pi, bx, by, 0.0])
    return np.asarray(rows, np.float32)


GRIDS = np.stack([_grid(t) for t in TASKS])  # [task, episode, 6]
SOURCE = np.array([OBJECT_INDEX[t.source] for t in TASKS], np.int32)
TARGET = np.array([OBJECT_INDEX[t.target] for t in TASKS], np.int32)
TASK_MAX_STEPS = np.array([t.max_steps for t in TASKS], np.int32)
Z_TOLERANCE = np.array([t.z_tolerance for t in TASKS], np.float32)
SOURCE_CLEAR = np.array([t.source_clear_of_table for t in TASKS], bool)
# Each task's nominal camera (position, look-at point): the scene's unless the task brings its own (the sink's).
CAMERA = np.array([t.camera or (CAMERA_POS, CAMERA_TARGET) for t in TASKS], np.float32)  # [task, 2, 3]
# The random variants of a fixed setup: around the grid's first episode, by these half widths, the target yaw 0.
AROUND_GRID = np.array([t.random_jitter is not None for t in TASKS], bool)
JITTER = np.array([t.random_jitter or (0.0, 0.0) for t in TASKS], np.float32)  # [task, (source, target)]


@struct.dataclass
class Layout:
    """Everything that differs between episodes, as arrays (so a batch of episodes is one pytree)."""

    task: Int[Array, ""]
    source_pose: Float[Array, "3"]  # x, y, yaw
    target_pose: Float[Array, "3"]
    camera_pos: Float[Array, "3"]
    camera_target: Float[Array, "3"]
    light_dir: Float[Array, "3"]
    tint: Float[Array, "nobj 3"]  # multiplies each object's colour
    embodiment: Int[Array, ""]  # 0: WidowX arm, 1: floating two-finger hand (see BridgeEnv.render)


def nominal_camera(task: Int[Array, ""]) -> tuple[Float[Array, "3"], Float[Array, "3"]]:
    camera = jnp.asarray(CAMERA)[task]
    return camera[0], camera[1]


def _light(elevation_deg: Float[Array, ""], azimuth: Float[Array, ""]) -> Float[Array, "3"]:
    el = jnp.deg2rad(elevation_deg)
    return -jnp.array([jnp.cos(el) * jnp.cos(azimuth), jnp.cos(el) * jnp.sin(azimuth), jnp.sin(el)])


_ROUND = np.array([o.shape == "disc" for o in OBJECTS])  # a disc: its footprint is a circle of radius half_extents[0]


def footprint_reach(obj: Int[Array, ""], yaw: Float[Array, ""], direction: Float[Array, "2"]) -> Float[Array, ""]:
    """How far object `obj` (at `yaw`) reaches from its centre along the unit vector `direction` (its support)."""
    hx, hy = jnp.asarray([o.half_extents[:2] for o in OBJECTS])[obj]
    axis_x = jnp.array([jnp.cos(yaw), jnp.sin(yaw)])
    axis_y = jnp.array([-jnp.sin(yaw), jnp.cos(yaw)])
    box = jnp.abs(direction @ axis_x) * hx + jnp.abs(direction @ axis_y) * hy
    return jnp.where(jnp.asarray(_ROUND)[obj], hx, box)


def footprints_overlap(
    obj_a: Int[Array, ""], pose_a: Float[Array, "3"], obj_b: Int[Array, ""], pose_b: Float[Array, "3"], margin=0.0
) -> Array:
    """Whether two objects' footprints (oriented rectangles, the plate a disc), grown by `margin`, may overlap.

    Separating-axis test over both rectangles' axes and the centre line: exact for two rectangles, conservative
    (may report an overlap that is not there) when a disc is involved.
    """
    delta = pose_b[:2] - pose_a[:2]
    centre_line = delta / jnp.maximum(jnp.linalg.norm(delta), 1e-9)
    axes = [centre_line] + [
        jnp.array([jnp.cos(y + q), jnp.sin(y + q)]) for y in (pose_a[2], pose_b[2]) for q in (0, jnp.pi / 2)
    ]
    separated = [
        jnp.abs(delta @ u) > footprint_reach(obj_a, pose_a[2], u) + footprint_reach(obj_b, pose_b[2], u) + margin
        for u in axes
    ]
    return ~jnp.any(jnp.stack(separated))


_CANDIDATES = 16  # source placements tried per episode; the first whose footprint clears the target's is used
_CLEARANCE = 0.01  # m between source and target footprints at reset


def _random_positions(key, task, src_yaw, tgt_yaw):
    """Source and target anywhere in the workspace, 12-20 cm apart or, for large pairs, 1-6 cm between their
    footprints (a task with `random_jitter`, the eggplant: around its grid's first episode).

    Footprints never overlap at reset: an interpenetrating pair is pushed apart by the solver, and a capsule (the
    carrot) then rolls away across the table for the whole episode. Of `_CANDIDATES` draws of the direction and
    distance, the first that clears the target by `_CLEARANCE` inside the workspace box is kept.
    """
    k1, k2, k3, k4, k5 = jax.random.split(key, 5)
    around_grid = jnp.asarray(AROUND_GRID)[task]
    src, tgt = jnp.asarray(SOURCE)[task], jnp.asarray(TARGET)[task]
    tgt_xy = jax.random.uniform(k1, (2,), minval=jnp.array([0.24, -0.08]), maxval=jnp.array([0.36, 0.12]))
    k2a, k2b = jax.random.split(k2)
    ang = jax.random.uniform(k3, (_CANDIDATES,), minval=-jnp.pi, maxval=jnp.pi)
    direction = jnp.stack([jnp.cos(ang), jnp.sin(ang)], -1)
    reach = jax.vmap(lambda u: footprint_reach(src, src_yaw, u) + footprint_reach(tgt, tgt_yaw, u))(direction)
    dist = jnp.maximum(  # large pairs (spoon and towel) sit further apart than 20 cm rather than overlap
        jax.random.uniform(k2a, (_CANDIDATES,), minval=0.12, maxval=0.20),
        reach + _CLEARANCE + jax.random.uniform(k2b, (_CANDIDATES,), minval=0.0, maxval=0.05),
    )
    candidates = jnp.clip(
        tgt_xy + dist[:, None] * direction,
        jnp.array([0.18, -0.20]),
        jnp.array([0.42, 0.22]),
    )
    tgt_pose = jnp.concatenate([tgt_xy, tgt_yaw[None]])
    clear = jax.vmap(
        lambda xy: ~footprints_overlap(src, jnp.concatenate([xy, src_yaw[None]]), tgt, tgt_pose, _CLEARANCE)
    )(candidates)
    # No candidate clears inside the workspace box (rare: a large pair near its edge): the first direction at the
    # smallest clearing distance, unclipped; the centre line then separates the two footprints.
    fallback = tgt_xy + (reach[0] + 2 * _CLEARANCE) * direction[0]
    src_xy = jnp.where(clear.any(), candidates[jnp.argmax(clear)], fallback)
    first = jnp.asarray(GRIDS)[task, 0]
    jitter = jnp.asarray(JITTER)[task]
    near_src = first[:2] + jax.random.uniform(k4, (2,), minval=-jitter[0], maxval=jitter[0])
    near_tgt = first[3:5] + jax.random.uniform(k5, (2,), minval=-jitter[1], maxval=jitter[1])
    src_xy = jnp.where(around_grid, near_src, src_xy)
    tgt_xy = jnp.where(around_grid, near_tgt, tgt_xy)
    return src_xy, tgt_xy


def sample_layout(
    key: Array, task: Int[Array, ""], variant: Int[Array, ""], episode: Int[Array, ""], embodiment: Int[Array, ""] = 0
) -> Layout:
    """The layout of one episode. GRID uses `episode` (0..23); RANDOM and HELD_OUT draw from `key`.

    `variant` may be traced: every variant's layout is computed and one is selected, so a batch may mix variants
    under one compiled reset.
    """
    if isinstance(variant, int | np.integer) and variant not in VARIANTS.values():
        raise ValueError(f"variant: expected one of {VARIANTS}, got {variant!r}")
    task = jnp.asarray(task, jnp.int32)
    variant = jnp.asarray(variant, jnp.int32)
    embodiment = jnp.asarray(embodiment, jnp.int32)
    cam_pos, cam_tgt = nominal_camera(task)
    nobj = len(OBJECTS)
    row = jnp.asarray(GRIDS)[task, jnp.asarray(episode) % EPISODES_PER_GRID]
    grid = Layout(
        task,
        row[:3],
        row[3:],
        cam_pos,
        cam_tgt,
        _light(jnp.float32(65.0), jnp.float32(0.6)),
        jnp.ones((nobj, 3)),
        embodiment,
    )
    keys = jax.random.split(key, 8)
    src_yaw = jax.random.uniform(keys[1], (), minval=-jnp.pi, maxval=jnp.pi)
    tgt_yaw = jax.random.uniform(keys[2], (), minval=-0.3, maxval=0.3) * ~jnp.asarray(AROUND_GRID)[task]
    src_xy, tgt_xy = _random_positions(keys[0], task, src_yaw, tgt_yaw)
    held = variant == HELD_OUT  # look ranges: RANDOM (training) vs HELD_OUT (never trained on)
    pick = lambda r, h: jnp.where(held, jnp.float32(h), jnp.float32(r))  # noqa: E731
    tint_mag = (pick(0.0, 0.15), pick(0.12, 0.25))
    el_range = (pick(50.0, 30.0), pick(80.0, 45.0))
    jitter = (pick(0.0, 0.03), pick(0.02, 0.05))
    sign = jnp.where(jax.random.bernoulli(keys[3], 0.5, (nobj, 3)), 1.0, -1.0)
    tint = 1 + sign * jax.random.uniform(keys[4], (nobj, 3), minval=tint_mag[0], maxval=tint_mag[1])
    elevation = jax.random.uniform(keys[5], (), minval=el_range[0], maxval=el_range[1])
    azimuth = jax.random.uniform(keys[6], (), minval=-jnp.pi, maxval=jnp.pi)
    direction = jax.random.normal(keys[7], (3,))
    direction = direction / jnp.linalg.norm(direction)
    magnitude = jax.random.uniform(jax.random.fold_in(keys[7], 1), (), minval=jitter[0], maxval=jitter[1])
    drawn = Layout(
        task,
        jnp.concatenate([src_xy, src_yaw[None]]),
        jnp.concatenate([tgt_xy, tgt_yaw[None]]),
        cam_pos + magnitude * direction,
        cam_tgt,
        _light(elevation, azimuth),
        tint,
        embodiment,
    )
    return jax.tree.map(lambda g, d: jnp.where(variant == GRID, g, d), grid, drawn)
