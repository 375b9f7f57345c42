"""End-effector delta control: a 7-D action moves a mocap target that is welded to the gripper.

Action (SIMPLER/Bridge convention): `[dx, dy, dz, droll, dpitch, dyaw, gripper]`. The translation (m) and the
rotation (rad, extrinsic roll-pitch-yaw) are expressed in the TCP-aligned frame: axes of the robot base, origin at
the TCP. Like SIMPLER's `use_target=True`, deltas accumulate on the previous target, not on the measured pose.
Per-step deltas are clamped and the target is kept inside a workspace box, so the weld never drags the arm through
the table or out of reach. Gripper: +1 opens, -1 closes (values in between interpolate).
"""

from __future__ import annotations

from dataclasses import dataclass

import jax.numpy as jnp
from jaxtyping import Array, Float

from vipra_jax.envs.scene import FINGER_RANGE, GRIP_CLOSED


@dataclass(frozen=True)
class ControlLimits:
    max_translation: float = 0.05  # m per control step
    max_rotation: float = 0.25  # rad per control step and axis
    workspace_low: tuple[float, float, float] = (0.05, -0.40, 0.005)
    workspace_high: tuple[float, float, float] = (0.55, 0.40, 0.40)


def euler_to_mat(rpy: Float[Array, "3"]) -> Float[Array, "3 3"]:
    """Extrinsic x-y-z (roll, pitch, yaw) rotation: R = Rz(yaw) Ry(pitch) Rx(roll)."""
    cr, sr = jnp.cos(rpy[0]), jnp.sin(rpy[0])
    cp, sp = jnp.cos(rpy[1]), jnp.sin(rpy[1])
    cy, sy = jnp.cos(rpy[2]), jnp.sin(rpy[2])
    return jnp.array(
        [
            [cy * cp, cy * sp * sr - sy * cr, cy * sp * cr + sy * sr],
            [sy * cp, sy * sp * sr + cy * cr, sy * sp * cr - cy * sr],
            [-sp, cp * sr, cp * cr],
        ]
    )


def mat_to_quat(rot: Float[Array, "3 3"]) -> Float[Array, "4"]:
    """Rotation matrix -> unit quaternion (w, x, y, z), branch-free (Shepperd's method via the largest diagonal)."""
    m = rot
    t = jnp.array(
        [
            m[0, 0] + m[1, 1] + m[2, 2],
            m[0, 0] - m[1, 1] - m[2, 2],
            -m[0, 0] + m[1, 1] - m[2, 2],
            -m[0, 0] - m[1, 1] + m[2, 2],
        ]
    )
    k = jnp.argmax(t)
    s = jnp.sqrt(jnp.maximum(1.0 + t[k], 1e-12)) * 2
    quats = jnp.array(
        [
            [s / 4, (m[2, 1] - m[1, 2]) / s, (m[0, 2] - m[2, 0]) / s, (m[1, 0] - m[0, 1]) / s],
            [(m[2, 1] - m[1, 2]) / s, s / 4, (m[0, 1] + m[1, 0]) / s, (m[0, 2] + m[2, 0]) / s],
            [(m[0, 2] - m[2, 0]) / s, (m[0, 1] + m[1, 0]) / s, s / 4, (m[1, 2] + m[2, 1]) / s],
            [(m[1, 0] - m[0, 1]) / s, (m[0, 2] + m[2, 0]) / s, (m[1, 2] + m[2, 1]) / s, s / 4],
        ]
    )
    q = quats[k]
    q = q * jnp.where(q[0] < 0, -1.0, 1.0)
    return q / jnp.linalg.norm(q)


def top_down(yaw: Float[Array, ""]) -> Float[Array, "3 3"]:
    """The TCP orientation pointing straight down with the fingers closing across `yaw`.

    The gripper's x axis is its approach direction and y the finger axis: x = -z_world, y = (-sin yaw, cos yaw, 0).
    """
    return euler_to_mat(jnp.array([0.0, 0.0, yaw])) @ jnp.array([[0.0, 0.0, 1.0], [0.0, 1.0, 0.0], [-1.0, 0.0, 0.0]])


def apply_action(
    target_pos: Float[Array, "3"],
    target_rot: Float[Array, "3 3"],
    action: Float[Array, "7"],
    limits: ControlLimits = ControlLimits(),
) -> tuple[Float[Array, "3"], Float[Array, "3 3"], Float[Array, ""]]:
    """New (target position, target rotation, finger position) after one action."""
    dpos = jnp.clip(action[:3], -limits.max_translation, limits.max_translation)
    drot = jnp.clip(action[3:6], -limits.max_rotation, limits.max_rotation)
    pos = jnp.clip(target_pos + dpos, jnp.asarray(limits.workspace_low), jnp.asarray(limits.workspace_high))
    rot = euler_to_mat(drot) @ target_rot
    opening = (jnp.clip(action[6], -1.0, 1.0) + 1) / 2  # 0 closed .. 1 open
    # Closed commands past the finger's joint limit so a grasped object is squeezed, as SIMPLER's gripper PD does.
    finger = GRIP_CLOSED + opening * (FINGER_RANGE[1] + 0.001 - GRIP_CLOSED)
    return pos, rot, finger


def rotation_error(rot: Float[Array, "3 3"], target: Float[Array, "3 3"]) -> Float[Array, ""]:
    """Angle (rad) of the rotation taking `rot` to `target`."""
    cos = (jnp.trace(rot.T @ target) - 1) / 2
    return jnp.arccos(jnp.clip(cos, -1.0, 1.0))
