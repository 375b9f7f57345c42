"""A batched, jittable scripted expert: approach -> descend -> grasp -> lift -> carry -> lower -> release -> retreat.

It reads privileged state (object poses) and emits the same 7-D delta actions a policy would. Per-episode noise
(speed, waypoint offsets, pauses) makes demonstrations diverse; the expert is also the proof that each task is
solvable in this simulator.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from flax import struct
from jaxtyping import Array, Float, Int

from vipra_jax.envs import tasks as T
from vipra_jax.envs.scene import OBJECTS

APPROACH, DESCEND, CLOSE, LIFT, CARRY, LOWER, RELEASE, RETREAT = range(8)
_HALF = jnp.asarray([o.half_extents for o in OBJECTS])
_ELONGATED = jnp.asarray([o.elongated for o in OBJECTS])
# The target's place behaviour (`ObjectSpec`): carry height, extra height over the place point, place noise scale,
# and whether its support is a floor inside it (a tray) rather than its top face.
_CARRY_Z = jnp.asarray([o.carry_height for o in OBJECTS], jnp.float32)
_PLACE_ABOVE = jnp.asarray([o.place_above for o in OBJECTS], jnp.float32)
_PLACE_SPREAD = jnp.asarray([o.place_spread for o in OBJECTS], jnp.float32)
_INSIDE = jnp.asarray([o.support is not None for o in OBJECTS])
FLOOR_TOP = 0.012  # a tray's floor top above its bottom (two wall half thicknesses)
PAD_HALF_LENGTH = 0.022  # finger pads reach this far below the TCP


@struct.dataclass
class ExpertState:
    phase: Int[Array, ""]
    phase_steps: Int[Array, ""]
    speed: Float[Array, ""]  # m per step
    offset: Float[Array, "2"]  # xy noise on the grasp point
    place_offset: Float[Array, "2"]  # xy noise on the place point
    pause: Int[Array, ""]  # extra steps at grasp and release


def init(key: Array, noise: float = 1.0) -> ExpertState:
    k1, k2, k3, k4 = jax.random.split(key, 4)
    return ExpertState(
        phase=jnp.int32(APPROACH),
        phase_steps=jnp.int32(0),
        speed=0.025 + noise * jax.random.uniform(k1, (), minval=-0.005, maxval=0.005),
        offset=noise * jax.random.uniform(k2, (2,), minval=-0.004, maxval=0.004),
        place_offset=noise * jax.random.uniform(k3, (2,), minval=-0.01, maxval=0.01),
        pause=jax.random.randint(k4, (), 0, 1 + int(round(2 * noise))),
    )


def _wrap(a):
    return (a + jnp.pi) % (2 * jnp.pi) - jnp.pi


def _yaw_of(quat):
    w, x, y, z = quat
    return jnp.arctan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z))


def grasp_yaw(object_yaw: Float[Array, ""], elongated: Array, current_yaw: Float[Array, ""] = 0.0) -> Float[Array, ""]:
    """Fingers close across the long axis; pick the equivalent yaw nearest the gripper's (least wrist travel).

    Relative to the current yaw, not to zero: an object lying at the wrap-around (a spoon at yaw +-pi/2) would
    otherwise flip the goal by half a turn whenever it wobbles, and the gripper would never finish aligning.
    """
    period = jnp.where(elongated, jnp.pi, jnp.pi / 2)
    return current_yaw + (object_yaw - current_yaw + period / 2) % period - period / 2


def _heights(src, tgt, src_pos, tgt_pos, half_src, half_tgt) -> tuple[Array, Array, Array]:
    """The grasp, carry and place heights of the TCP for source `src` onto target `tgt` (their spec's behaviour)."""
    grasp_z = jnp.maximum(src_pos[2], PAD_HALF_LENGTH + 0.004)
    support_top = jnp.where(_INSIDE[tgt], tgt_pos[2] - half_tgt[2] + FLOOR_TOP, tgt_pos[2] + half_tgt[2])
    place_z = jnp.maximum(support_top + half_src[2] + 0.012, PAD_HALF_LENGTH + 0.006) + _PLACE_ABOVE[tgt]
    return grasp_z, _CARRY_Z[tgt], place_z


def act(env_state, expert: ExpertState, body_ids, tcp_site: int) -> tuple[Float[Array, "7"], ExpertState]:
    """The next action and expert state (`body_ids`, `tcp_site`: `BridgeEnv.object_body`, `BridgeEnv.tcp_site`)."""
    data, info = env_state.data, env_state.info
    task = info["layout"].task
    src, tgt = jnp.asarray(T.SOURCE)[task], jnp.asarray(T.TARGET)[task]
    bodies = jnp.asarray(body_ids)
    src_pos, tgt_pos = data.xpos[bodies[src]], data.xpos[bodies[tgt]]
    src_com = data.xipos[bodies[src]]  # grasp at the centre of mass (the spoon's is off its frame origin)
    src_yaw = _yaw_of(data.xquat[bodies[src]])
    half_src, half_tgt = _HALF[src], _HALF[tgt]
    grasp_z, lift_z, place_z = _heights(src, tgt, src_pos, tgt_pos, half_src, half_tgt)
    hover = 0.10
    grasp_xy = src_com[:2] + expert.offset
    place_xy = tgt_pos[:2] + expert.place_offset * _PLACE_SPREAD[tgt]

    pos = info["target_pos"]
    waypoints = jnp.array(
        [
            [*grasp_xy, grasp_z + hover],  # APPROACH
            [*grasp_xy, grasp_z],  # DESCEND
            pos,  # CLOSE: hold still (chasing the held object's centre would drag it along with the gripper)
            [*pos[:2], lift_z],  # LIFT: straight up from where the grasp closed
            [*place_xy, lift_z],  # CARRY
            [*place_xy, place_z],  # LOWER
            [*place_xy, place_z],  # RELEASE
            [*place_xy, lift_z],  # RETREAT
        ]
    )
    phase = expert.phase
    goal = waypoints[phase]
    rot = info["target_rot"]
    cur_yaw = jnp.arctan2(-rot[0, 1], rot[1, 1])
    yaw_g = grasp_yaw(src_yaw, _ELONGATED[src], cur_yaw)
    err = goal - pos
    dist = jnp.linalg.norm(err)
    # Slow down near the object (a descent must not knock it over) and while the grip takes the load.
    slow = (phase == DESCEND) | (phase == LOWER) | ((phase == LIFT) & (pos[2] < grasp_z + 0.04))
    speed = jnp.where(slow, 0.6 * expert.speed, expert.speed)
    dpos = err * jnp.minimum(1.0, speed / jnp.maximum(dist, 1e-6))
    dyaw = jnp.clip(_wrap(yaw_g - cur_yaw), -0.2, 0.2) * (phase <= DESCEND)
    closed = (phase >= CLOSE) & (phase < RELEASE)
    gripper = jnp.where(closed, -1.0, 1.0)
    action = jnp.concatenate([dpos, jnp.array([0.0, 0.0, dyaw, gripper])])

    arrived = dist < 0.006
    # Alignment is judged on the measured gripper, which lags the welded target: descending while the fingers
    # still turn is what pushes thin objects (the spoon) away.
    tcp_rot = data.site_xmat[tcp_site].reshape(3, 3)
    measured_yaw = jnp.arctan2(-tcp_rot[0, 1], tcp_rot[1, 1])
    aligned = (jnp.abs(_wrap(yaw_g - cur_yaw)) < 0.05) & (jnp.abs(_wrap(yaw_g - measured_yaw)) < 0.08)
    waits = jnp.array([0, 0, 3, 0, 0, 0, 2, 0]) + jnp.where((phase == CLOSE) | (phase == RELEASE), expert.pause, 0)
    steps = expert.phase_steps + 1
    done_here = jnp.where(phase <= DESCEND, arrived & aligned, arrived) & (steps > waits[phase])
    next_phase = jnp.where(done_here, jnp.minimum(phase + 1, RETREAT), phase)
    new = expert.replace(phase=next_phase, phase_steps=jnp.where(done_here, 0, steps))
    return action, new


QUERY_TOL = 0.006  # m: `act`'s own arrival test


def phase_in(env_state, body_ids) -> Int[Array, ""]:
    """The phase the expert would be in at a state it did not steer itself (a policy's), read off the state:
    holding the source (check_grasp): LIFT below the carry height, CARRY until above the place point, then LOWER
    and RELEASE at the place height; the source already on the target and not held: RETREAT; otherwise APPROACH
    until aligned above the grasp point, DESCEND to the grasp height, then CLOSE. The geometry is `act`'s, without
    the per-episode noise (`query`)."""
    data, info = env_state.data, env_state.info
    task = info["layout"].task
    src, tgt = jnp.asarray(T.SOURCE)[task], jnp.asarray(T.TARGET)[task]
    bodies = jnp.asarray(body_ids)
    src_pos, tgt_pos, src_com = data.xpos[bodies[src]], data.xpos[bodies[tgt]], data.xipos[bodies[src]]
    half_src, half_tgt = _HALF[src], _HALF[tgt]
    grasp_z, lift_z, place_z = _heights(src, tgt, src_pos, tgt_pos, half_src, half_tgt)
    pos, rot = info["target_pos"], info["target_rot"]
    cur_yaw = jnp.arctan2(-rot[0, 1], rot[1, 1])
    aligned = jnp.abs(_wrap(grasp_yaw(_yaw_of(data.xquat[bodies[src]]), _ELONGATED[src], cur_yaw) - cur_yaw)) < 0.05
    held = env_state.metrics["grasp"] > 0
    over_place = jnp.linalg.norm(pos[:2] - tgt_pos[:2]) < QUERY_TOL
    over_grasp = (jnp.linalg.norm(pos[:2] - src_com[:2]) < QUERY_TOL) & aligned
    carrying = jnp.where(pos[2] < lift_z - QUERY_TOL, LIFT, CARRY)
    placing = jnp.where(jnp.abs(pos[2] - place_z) < QUERY_TOL, RELEASE, LOWER)
    reaching = jnp.where(over_grasp, jnp.where(pos[2] > grasp_z + QUERY_TOL, DESCEND, CLOSE), APPROACH)
    free = jnp.where(env_state.metrics["src_on_target"] > 0, RETREAT, reaching)
    return jnp.where(held, jnp.where(over_place, placing, carrying), free).astype(jnp.int32)


def query(env_state, body_ids, tcp_site: int) -> Float[Array, "7"]:
    """The noise-free expert's action at any state (the phase from `phase_in`): what it would do where a policy is."""
    expert = ExpertState(
        phase=phase_in(env_state, body_ids),
        phase_steps=jnp.int32(0),
        speed=jnp.float32(0.025),
        offset=jnp.zeros(2, jnp.float32),
        place_offset=jnp.zeros(2, jnp.float32),
        pause=jnp.int32(0),
    )
    return act(env_state, expert, body_ids, tcp_site)[0]


@struct.dataclass
class PlayState:
    """Random smooth motion ("play"): per-episode sinusoid mixtures for each axis, gripper toggles."""

    freq: Float[Array, "3 2"]
    phase: Float[Array, "3 2"]
    amp: Float[Array, "3 2"]
    toggle_every: Int[Array, ""]


def play_init(key: Array) -> PlayState:
    k1, k2, k3, k4 = jax.random.split(key, 4)
    return PlayState(
        freq=jax.random.uniform(k1, (3, 2), minval=0.05, maxval=0.35),
        phase=jax.random.uniform(k2, (3, 2), minval=0, maxval=2 * jnp.pi),
        amp=jax.random.uniform(k3, (3, 2), minval=0.004, maxval=0.012),
        toggle_every=jax.random.randint(k4, (), 6, 16),
    )


def play_act(env_state, play: PlayState) -> Float[Array, "7"]:
    """Smooth deltas (sum of two sinusoids per axis) pulled back towards the workspace centre; gripper toggles."""
    t = env_state.info["step"].astype(jnp.float32)
    dpos = jnp.sum(play.amp * jnp.sin(play.freq * t + play.phase), axis=-1)
    pos = env_state.info["target_pos"]
    centre = jnp.array([0.30, 0.0, 0.10])
    dpos = dpos + 0.05 * (centre - pos)  # a weak spring keeps play inside the reachable workspace
    gripper = jnp.where((env_state.info["step"] // play.toggle_every) % 2 == 0, 1.0, -1.0)
    return jnp.concatenate([dpos, jnp.zeros(3), gripper[None]])


@struct.dataclass
class CollectorState:
    expert: ExpertState
    play: PlayState
    is_play: Array  # bool: this episode plays instead of solving the task


def collector_init(key: Array, is_play: Array, noise: float = 1.0) -> CollectorState:
    k1, k2 = jax.random.split(key)
    return CollectorState(init(k1, noise), play_init(k2), jnp.asarray(is_play))


def collector_act(env_state, c: CollectorState, body_ids, tcp_site: int) -> tuple[Float[Array, "7"], CollectorState]:
    """Expert or play per episode, in one traced function (so data collection compiles one step, not two)."""
    expert_action, expert = act(env_state, c.expert, body_ids, tcp_site)
    action = jnp.where(c.is_play, play_act(env_state, c.play), expert_action)
    return action, c.replace(expert=expert)
