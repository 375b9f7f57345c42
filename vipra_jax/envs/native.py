"""The Bridge physics in MuJoCo's C engine: a batch of worlds stepped on CPU threads, between jitted JAX halves.

`BridgeEnv.step` is `command` (action -> mocap weld target, gripper command) -> physics -> `advance` (metrics,
observation, rendering). With `physics.backend native`, `command` and `advance` stay the jitted JAX functions of
the MJX path and only the 40 substeps of each control period run in C: `mujoco.batch.Batch` steps every world's
`mjSTATE_INTEGRATION` row (qpos, qvel, warm start, controls, mocap pose) on a thread pool, bit-identical at any
thread count, 40-65x MJX's speed on a 2-core CPU (benchmarks/RESULTS.md). The fields the JAX code reads are
copied out after each call into a `NativeData`, which stands in for `mjx.Data` in `State.data`.

The model is the env's own MJCF (the same `mjModel` MJX was put from) plus one `distance` sensor per contact pair:
sensors do not feed back into the dynamics, and they give the metrics what MJX's contact list gives them, each
pair's signed distance, including gaps under 0.5 mm that MuJoCo C would not report as contacts at zero margin.
Derived fields (positions, frames, sensors) describe the state before the last substep, as `mjx.step`'s do.

Differences from MJX, measured in benchmarks/RESULTS.md ("Native physics"): float64 instead of float32, and C's
colliders (box-box keeps up to 8 contacts a pair where MJX keeps 4): over the first 10 control steps of the same
actions the TCP stays within 0.02 mm and the objects within 1 mm. Only the weld controller is supported: the `ik`
controller solves its IK on an `mjx.Data`.
"""

from __future__ import annotations

import importlib.util
from collections.abc import Callable
from typing import Any

import jax
import mujoco
import numpy as np
from flax import struct
from jaxtyping import Array, Float, Int
from mujoco import batch as mjbatch

from vipra_jax.envs.scene import scene_xml

BACKENDS = ("mjx", "native", "warp")  # warp: `warp.WarpEnv`, MuJoCo Warp inside the jit
DISTANCE_CUTOFF = 0.01  # m: the sensors report min(distance, cutoff); the metrics look at distances <= 0.5 mm


@struct.dataclass
class NativeData:
    """The physics state the JAX code reads (one world; batched along a leading axis), float32 as in MJX."""

    qpos: Float[np.ndarray, " nq"]
    qvel: Float[np.ndarray, " nv"]
    ctrl: Float[np.ndarray, " nu"]
    mocap_pos: Float[np.ndarray, "nmocap 3"]
    mocap_quat: Float[np.ndarray, "nmocap 4"]
    xpos: Float[np.ndarray, "nbody 3"]
    xipos: Float[np.ndarray, "nbody 3"]
    xquat: Float[np.ndarray, "nbody 4"]
    site_xpos: Float[np.ndarray, "nsite 3"]
    site_xmat: Float[np.ndarray, "nsite 3 3"]
    geom_xpos: Float[np.ndarray, "ngeom 3"]
    geom_xmat: Float[np.ndarray, "ngeom 3 3"]
    contact_geom: Int[np.ndarray, "npair 2"]  # one row per contact pair of the model
    contact_dist: Float[np.ndarray, " npair"]  # its signed distance (capped at DISTANCE_CUTOFF)


def check_backend(backend: str, controller: str = "weld") -> None:
    if backend not in BACKENDS:
        raise ValueError(f"physics.backend: expected one of {BACKENDS}, got {backend!r}")
    if backend == "native" and controller != "weld":
        raise ValueError(f"physics.backend native: drives the weld controller only, got controller {controller!r}")
    if backend == "warp" and importlib.util.find_spec("warp") is None:
        raise ValueError("physics.backend warp: needs the warp-lang package (pip install -e '.[warp]'), not installed")


def native_model(env) -> mujoco.MjModel:
    """`env`'s MJCF with a distance sensor per contact pair (the sensors leave the dynamics bit-identical)."""
    m = env.mj_model
    name = lambda i: mujoco.mj_id2name(m, mujoco.mjtObj.mjOBJ_GEOM, int(i))  # noqa: E731
    sensors = "\n".join(
        f'    <distance geom1="{name(a)}" geom2="{name(b)}" cutoff="{DISTANCE_CUTOFF}"/>'
        for a, b in zip(m.pair_geom1, m.pair_geom2, strict=True)
    )
    xml = scene_xml(env.cfg.physics, env.objects)
    model = mujoco.MjModel.from_xml_string(xml.replace("</mujoco>", f"  <sensor>\n{sensors}\n  </sensor>\n</mujoco>"))
    if (model.nq, model.nv, model.ngeom, model.npair, model.nsensordata) != (m.nq, m.nv, m.ngeom, m.npair, m.npair):
        raise RuntimeError("native model: expected the env's model plus one distance sensor per contact pair")
    return model


class NativePhysics:
    """`num_worlds` MuJoCo C worlds of `env`'s model on `threads` threads (0: every CPU core).

    Host-side and stateful (the float64 simulation state lives in the batch's rows); `reset` and `step` take the
    physics inputs `BridgeEnv.initial_inputs` / `BridgeEnv.command` produce, batched, and return a `NativeData`.
    """

    def __init__(self, env, num_worlds: int, threads: int = 0):
        check_backend("native", env.cfg.physics.controller)
        if num_worlds < 1 or threads < 0:
            raise ValueError(f"native physics: num_worlds ({num_worlds}) must be >= 1 and threads ({threads}) >= 0")
        self.model = native_model(env)
        self.num_worlds = num_worlds
        self.substeps = env.n_substeps
        self.batch = mjbatch.Batch(self.model, num_worlds, nthread=threads)
        b = self.batch
        self._inputs = {k: b.bind(k) for k in ("qpos", "qvel", "ctrl", "mocap_pos", "mocap_quat")}
        self._outputs = {k: b.bind(k) for k in ("xpos", "xipos", "xquat", "site_xpos", "site_xmat")}
        self._outputs |= {k: b.bind(k) for k in ("geom_xpos", "geom_xmat", "sensordata")}
        m = self.model
        self._pairs = np.broadcast_to(
            np.stack([m.pair_geom1, m.pair_geom2], axis=-1).astype(np.int32), (num_worlds, m.npair, 2)
        )

    def reset(self, inputs: dict[str, np.ndarray]) -> NativeData:
        """Every world from MuJoCo's defaults with `inputs` (qpos, ctrl, mocap pose: [B, ...]) set, forwarded."""
        self.batch.reset(stage=mujoco.mjtStage.mjSTAGE_NONE)
        self._set(inputs)
        self.batch.forward()
        return self._data()

    def step(self, inputs: dict[str, np.ndarray]) -> NativeData:
        """One control period: `inputs` (ctrl, mocap pose: [B, ...]) held over `substeps` calls to mj_step."""
        self._set(inputs)
        self.batch.step(nstep=self.substeps)
        return self._data()

    def _set(self, inputs: dict[str, np.ndarray]) -> None:
        for k, v in inputs.items():
            self._inputs[k][...] = np.asarray(v).reshape(self._inputs[k].shape)

    def _data(self) -> NativeData:
        f32 = lambda x: np.asarray(x, np.float32)  # noqa: E731
        state, out, b = self._inputs, self._outputs, self.num_worlds
        return NativeData(
            qpos=f32(state["qpos"]),
            qvel=f32(state["qvel"]),
            ctrl=f32(state["ctrl"]),
            mocap_pos=f32(state["mocap_pos"]),
            mocap_quat=f32(state["mocap_quat"]),
            xpos=f32(out["xpos"]),
            xipos=f32(out["xipos"]),
            xquat=f32(out["xquat"]),
            site_xpos=f32(out["site_xpos"]),
            site_xmat=f32(out["site_xmat"]).reshape(b, -1, 3, 3),
            geom_xpos=f32(out["geom_xpos"]),
            geom_xmat=f32(out["geom_xmat"]).reshape(b, -1, 3, 3),
            contact_geom=self._pairs,
            contact_dist=f32(out["sensordata"]),
        )


class NativeEnv:
    """A batch of `BridgeEnv` episodes on `NativePhysics`, behind the env contract of `VmapWrapper(env)`.

    `reset(rng)` ([B, 2] keys, drawn from the config as `env.reset` draws), `reset_to(rng, task, variant, episode,
    embodiment)` (each [B]), `step(states, actions)`, `action_size`, `observation_size`, `dt`, `n_substeps` and
    `unwrapped` (the per-episode `BridgeEnv`), as brax's `VmapWrapper` gives them for the MJX env. It is host-side
    (the physics state lives in the C worlds), so jitted trainers such as brax's PPO cannot drive it. The JAX
    halves (`initial`, `begin`, `command`, `advance`) are jitted once per instance.
    """

    backend = "native"

    def __init__(self, env, num_worlds: int, threads: int = 0):
        self.env = env
        self.physics = NativePhysics(env, num_worlds, threads)
        self.num_worlds = num_worlds
        self._draw = jax.jit(jax.vmap(env.draw))
        self._initial = jax.jit(jax.vmap(self.initial))
        self._begin = jax.jit(jax.vmap(env.begin))
        self._command = jax.jit(jax.vmap(env.command))
        self._advance = jax.jit(jax.vmap(env.advance))

    @property
    def action_size(self) -> int:
        return self.env.action_size

    @property
    def observation_size(self) -> dict[str, tuple[int, ...]]:
        return self.env.observation_size

    @property
    def dt(self) -> float:
        return self.env.dt

    @property
    def sim_dt(self) -> float:
        return self.env.sim_dt

    @property
    def n_substeps(self) -> int:
        return self.env.n_substeps

    @property
    def unwrapped(self):
        return self.env

    def initial(self, rng, task, variant, episode, embodiment):
        """One episode's `Start` and its first physics inputs (traceable; vmap it)."""
        start = self.env.initial(rng, task, variant, episode, embodiment)
        return start, self.env.initial_inputs(start)

    def reset(self, rng: Array):
        """New episodes drawn from the env's config, one per key (`rng` [B, 2]), as `jax.vmap(env.reset)` draws."""
        return self.reset_to(*self._draw(rng))

    def reset_to(self, rng: Array, task: Array, variant: Array, episode: Array, embodiment: Array):
        """New episodes (every argument [B]; `rng` [B, 2])."""
        return self.begin(*self._initial(rng, task, variant, episode, embodiment))

    def begin(self, start, inputs: dict[str, Array]):
        """The first states of a batch of episodes from their `Start`s and first physics inputs."""
        return self._begin(start, self.physics.reset(jax.device_get(inputs)))

    def step(self, states, actions: Float[Array, "B 7"]):
        info, command = self._command(states, actions)
        return self._advance(states, info, self.physics.step(jax.device_get(command)))


def host_scan(
    decide: Callable[[Any], tuple[Any, dict[str, Array]]],
    physics: NativePhysics,
    settle: Callable[[Any, NativeData], tuple[Any, Any]],
    carry: Any,
    num_steps: int,
) -> tuple[Any, Any]:
    """`lax.scan` over control steps with the physics on the host, for loops whose step is split around it.

    `decide(carry) -> (carry, physics inputs)` and `settle(carry, data) -> (carry, record)` are jitted by the
    caller; records come back stacked along a leading step axis, as from `lax.scan`, as numpy arrays.
    """
    records = []
    for _ in range(num_steps):
        carry, inputs = decide(carry)
        carry, record = settle(carry, physics.step(jax.device_get(inputs)))
        records.append(jax.device_get(record))
    return carry, jax.tree.map(lambda *xs: np.stack(xs), *records)
