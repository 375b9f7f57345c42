"""The Bridge physics in MuJoCo Warp, inside the env's jit: `physics.backend warp`.

`WarpEnv` is `BridgeEnv` with its physics (the reset's forward pass, each control period's 40 substeps) run by
MJX's Warp implementation (`mjx.put_model(impl="warp")`: MuJoCo Warp's kernels called through XLA's FFI, on CPU or
a CUDA GPU; needs `warp-lang`). Everything else (layouts, commands, metrics, observations, rendering) is the MJX
env's code, and reset and step stay pure and jittable under `jax.vmap`, so every MJX caller (the closed loop's
scan, collect's rollout, brax's wrappers) runs it unchanged.

The model is the native backend's (`native.native_model`: the env's MJCF plus one `distance` sensor per contact
pair). Warp keeps contacts as one flat list for all worlds, so `State.data` is a `WarpData`, the `NativeData`
view the metrics already read for MuJoCo C (poses, frames, each pair's signed distance from its sensor), plus the
two fields that carry the simulation from one control period to the next (the solver's warm start; qpos, qvel,
ctrl and the mocap pose are already in the view). Each control period starts a fresh Warp `Data` from them: a
Warp `Data` inside `State` would hold its all-world contact buffer once per world.

Buffer sizes: `naconmax` (contacts) counts every world of the call, `njmax` (constraint rows) one world. The env
asks for CONTACTS_PER_WORLD contacts a world times the size of the `jax.vmap` it runs under (read by
`per_world_buffers`; one level of vmap: nested vmaps size it by the innermost axis). A world whose buffers overflowed
in a control period (contacts or constraint rows dropped) is treated as a non-finite one (`BridgeEnv.step`): it
keeps its last state and its episode is flagged `diverged` and done.
"""

from __future__ import annotations

import atexit
import functools
from collections.abc import Callable
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct
from jaxtyping import Array, Bool, Float, Int
from mujoco import mjx

from vipra_jax.envs.bridge_env import BridgeEnv, EnvConfig, Start
from vipra_jax.envs.native import NativeData, check_backend, native_model

# Per world, with room: on the full scene the expert's grid episodes (2 a task, 60 steps) peaked at 116 contacts (the
# pairs' own plus the distance sensors', which Warp also keeps in its contact list: up to 8 for a box pair) and 199
# constraint rows (4 a pyramidal contact, 6 the weld, the joint limits).
CONTACTS_PER_WORLD = 256
CONSTRAINTS_PER_WORLD = 512
# MuJoCo Warp's `OverflowType` bits that mean dropped contacts or constraint rows (not solver iteration limits)
BUFFER_OVERFLOW = (1 << 0) | (1 << 1) | (1 << 2) | (1 << 3) | (1 << 4)  # NEFC, NJMAX_NNZ, BROADPHASE, NARROWPHASE, CCD
STATE_FIELDS = ("qpos", "qvel", "qacc_warmstart", "ctrl", "mocap_pos", "mocap_quat")


@struct.dataclass
class WarpData(NativeData):
    """`NativeData` (what the JAX code reads) plus what carries a Warp world into its next control period."""

    qacc_warmstart: Float[Array, " nv"]  # the constraint solver's warm start (MuJoCo's integration state)
    overflow: Int[Array, ""]  # Warp's overflow bits over the last physics call (BUFFER_OVERFLOW: contacts dropped)


def per_world_buffers(fn: Callable[[int, Any], Any]) -> Callable[[Any], Any]:
    """`fn(worlds, x)` (one world's computation) as `f(x)`, with `worlds` the size of the `jax.vmap` `f` runs
    under (1 without one): what Warp's all-world contact buffer is sized by. Outputs come back batched."""

    @jax.custom_batching.custom_vmap
    def f(x):
        return fn(1, x)

    @f.def_vmap
    def rule(axis_size: int, in_batched: Any, x: Any):
        x = jax.tree.map(lambda a, b: a if b else jnp.broadcast_to(a, (axis_size, *a.shape)), x, in_batched[0])
        out = jax.vmap(functools.partial(fn, axis_size))(x)
        return out, jax.tree.map(lambda _: True, out)

    return f


def _finish_in_flight() -> None:
    """Wait for every array still being computed. On CPU, Warp's kernels call back into Python from XLA's threads:
    a process that exits with one in flight hangs in the interpreter's shutdown instead of exiting (seen with
    warp-lang 1.20.1), so this runs at exit, while those calls can still be served."""
    for a in jax.live_arrays():
        a.block_until_ready()


class WarpEnv(BridgeEnv):
    """`BridgeEnv` on MuJoCo Warp (module docstring); the same constructor, contract and `State`."""

    backend = "warp"

    def __init__(self, cfg: EnvConfig = EnvConfig()):
        check_backend(self.backend, cfg.physics.controller)  # one line where warp-lang is missing
        import warp  # noqa: PLC0415  (optional dependency)

        warp.config.log_level = warp.LOG_WARNING  # no line per kernel module loaded
        atexit.unregister(_finish_in_flight)  # once per process, however many envs
        atexit.register(_finish_in_flight)
        super().__init__(cfg)
        self.warp_mj_model = native_model(self)
        mw = mjx.put_model(self.warp_mj_model, impl="warp")
        # Warp prints a line per world whenever an overflow bit is set; the solver's iteration limit (4, as in MJX)
        # is reached on most substeps by design, so only the buffer overflows are worth a line
        opt = mw.opt.replace(_impl=mw.opt._impl.replace(warn_overflow=BUFFER_OVERFLOW))
        self.warp_model = mw.replace(opt=opt)
        m = self.warp_mj_model
        self._pairs = np.stack([m.pair_geom1, m.pair_geom2], axis=-1).astype(np.int32)
        self._fresh_data: dict[int, mjx.Data] = {}
        self._forward = per_world_buffers(self._forward_world)
        self._substeps = per_world_buffers(self._substeps_world)

    def _reset_physics(self, start: Start) -> WarpData:
        """A full Warp forward pass at the episode's first state (poses, contacts, the distance sensors)."""
        zeros = jnp.zeros(self.mj_model.nv, jnp.float32)
        return self._forward(self.initial_inputs(start) | {"qvel": zeros, "qacc_warmstart": zeros})

    def _physics(self, data: WarpData) -> WarpData:
        return self._substeps({k: getattr(data, k) for k in STATE_FIELDS})

    def _physics_ok(self, data: WarpData) -> Bool[Array, ""]:
        return super()._physics_ok(data) & ((data.overflow & BUFFER_OVERFLOW) == 0)

    def _ik_data(self, data: WarpData) -> mjx.Data:
        # the IK reads kinematics only: an MJX-JAX `Data` at the world's qpos (and mocap pose) has them
        return mjx.make_data(self.mjx_model).replace(
            qpos=data.qpos, mocap_pos=data.mocap_pos, mocap_quat=data.mocap_quat
        )

    # ------------------------------------------------------------------ one world (under `per_world_buffers`)
    def _fresh(self, worlds: int, state: dict[str, Array]) -> mjx.Data:
        """A zeroed Warp `Data` (buffers for `worlds` worlds) holding one world's integration state."""
        if worlds not in self._fresh_data:
            with jax.ensure_compile_time_eval():  # concrete arrays, reusable by every later trace
                self._fresh_data[worlds] = mjx.make_data(
                    self.warp_mj_model,
                    impl="warp",
                    naconmax=CONTACTS_PER_WORLD * worlds,
                    njmax=CONSTRAINTS_PER_WORLD,
                )
        return self._fresh_data[worlds].replace(**state)

    def _forward_world(self, worlds: int, state: dict[str, Array]) -> WarpData:
        return self._view(mjx.forward(self.warp_model, self._fresh(worlds, state)))

    def _substeps_world(self, worlds: int, state: dict[str, Array]) -> WarpData:
        d = jax.lax.scan(
            lambda d, _: (mjx.step(self.warp_model, d), None),
            self._fresh(worlds, state),
            None,
            length=self.n_substeps,
        )[0]
        return self._view(d)

    def _view(self, d: mjx.Data) -> WarpData:
        """The fields the JAX code reads; derived ones describe the state before the last substep, as in MJX."""
        return WarpData(
            qpos=d.qpos,
            qvel=d.qvel,
            ctrl=d.ctrl,
            mocap_pos=d.mocap_pos,
            mocap_quat=d.mocap_quat,
            xpos=d.xpos,
            xipos=d.xipos,
            xquat=d.xquat,
            site_xpos=d.site_xpos,
            site_xmat=d.site_xmat,
            geom_xpos=d.geom_xpos,
            geom_xmat=d.geom_xmat,
            contact_geom=jnp.asarray(self._pairs),
            contact_dist=d.sensordata,
            qacc_warmstart=d.qacc_warmstart,
            overflow=d._impl.overflow.astype(jnp.int32),  # MJX 3.17 keeps it in the implementation data
        )
