"""Differential inverse kinematics for the `ik` controller: a TCP pose target -> arm joint position targets.

Damped least squares on the 6 arm joints, a few Gauss-Newton iterations per control step (`mjx.kinematics` +
`mjx.com_pos` + `mjx.jac`), each clipped to the joint ranges. The joint targets feed position actuators; the arm
bodies carry `gravcomp`, so the actuators only fight inertia and contacts, not gravity (docs/sources.md §5).
"""

from __future__ import annotations

from dataclasses import dataclass

import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float
from mujoco import mjx


@dataclass(frozen=True)
class ArmIndex:
    """Where the arm lives in the model: qpos/dof addresses of its joints, their ranges, the TCP site and body."""

    qpos: np.ndarray  # [6] qpos addresses
    dof: np.ndarray  # [6] dof addresses
    low: np.ndarray  # [6]
    high: np.ndarray  # [6]
    tcp_site: int
    tcp_body: int

    @classmethod
    def build(cls, m, joints: tuple[str, ...], tcp_site: str = "tcp") -> ArmIndex:
        ids = [m.joint(j).id for j in joints]
        site = m.site(tcp_site).id
        return cls(
            qpos=np.array([m.jnt_qposadr[i] for i in ids]),
            dof=np.array([m.jnt_dofadr[i] for i in ids]),
            low=np.array([m.jnt_range[i, 0] for i in ids], np.float32),
            high=np.array([m.jnt_range[i, 1] for i in ids], np.float32),
            tcp_site=site,
            tcp_body=int(m.site_bodyid[site]),
        )


def pose_error(
    pos: Float[Array, "3"], rot: Float[Array, "3 3"], target_pos: Float[Array, "3"], target_rot: Float[Array, "3 3"]
) -> Float[Array, "6"]:
    """[position error, rotation error as a small-angle vector] in the world frame."""
    rot_err = 0.5 * jnp.sum(jnp.cross(rot.T, target_rot.T), axis=0)
    return jnp.concatenate([target_pos - pos, rot_err])


def solve(
    model: mjx.Model,
    data: mjx.Data,
    arm: ArmIndex,
    q_init: Float[Array, "6"],
    target_pos: Float[Array, "3"],
    target_rot: Float[Array, "3 3"],
    iterations: int = 5,
    damping: float = 1e-3,
) -> Float[Array, "6"]:
    """Arm joint positions that put the TCP at the target pose, starting from `q_init` (the last joint targets)."""
    qadr, dadr = jnp.asarray(arm.qpos), jnp.asarray(arm.dof)
    low, high = jnp.asarray(arm.low), jnp.asarray(arm.high)

    def iterate(_, q):
        d = mjx.com_pos(model, mjx.kinematics(model, data.replace(qpos=data.qpos.at[qadr].set(q))))
        pos, rot = d.site_xpos[arm.tcp_site], d.site_xmat[arm.tcp_site].reshape(3, 3)
        jacp, jacr = mjx.jac(model, d, pos, jnp.int32(arm.tcp_body))
        jac = jnp.concatenate([jacp[dadr].T, jacr[dadr].T])  # [6, 6]
        err = pose_error(pos, rot, target_pos, target_rot)
        dq = jac.T @ jnp.linalg.solve(jac @ jac.T + damping * jnp.eye(6), err)
        return jnp.clip(q + dq, low, high)

    return jax.lax.fori_loop(0, iterations, iterate, q_init)
