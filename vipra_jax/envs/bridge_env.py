"""The MJX WidowX Bridge environment behind MuJoCo Playground's `MjxEnv` contract (docs/env_contract.md).

`reset(rng) -> State` draws the task, episode, variant and embodiment from the `EnvConfig`; `reset_to(rng, task,
variant, episode, embodiment)` starts a given episode (what the stages and evals call); `step(State, action) ->
State`; `action_size`, `observation_size`, `dt`, `sim_dt`, `n_substeps`, `unwrapped`. A `State(data, obs, reward,
done, metrics, info)` pytree, batched with `jax.vmap`, physics substeps in `lax.scan`, pixels rendered in the same
jit. brax's training wrappers drive it through `vipra_jax.envs.brax_wrappers`. brax's `PipelineEnv` is not used: its
MJX pipeline converts every substep's `mjx.Data` into brax's own state, and the env owns its model and renderer.
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace
from typing import Any

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
from flax import struct
from jaxtyping import Array, Bool, Float, Int
from mujoco import mjx

from vipra_jax.envs import ik
from vipra_jax.envs import tasks as T
from vipra_jax.envs.control import ControlLimits, apply_action, mat_to_quat, top_down
from vipra_jax.envs.metrics import MetricTables, step_metrics
from vipra_jax.envs.render import Camera, RayCaster
from vipra_jax.envs.scene import (
    ARM_JOINTS,
    OBJECTS,
    RENDER_GROUPS,
    PhysicsConfig,
    object_collision_geoms,
    park_position,
    scene_xml,
)

HAND_RGB = (0.87, 0.68, 0.56)
ROBOT_BODIES = (
    "base_link",
    "shoulder_link",
    "upper_arm_link",
    "upper_forearm_link",
    "lower_forearm_link",
    "wrist_link",
    "gripper_link",
    "left_finger_link",
    "right_finger_link",
)
ACTION_DIM = 7
PROPRIO_DIM = 8  # tcp position (3), tcp quaternion (4), gripper opening (0 closed .. 1 open)
# obs["state"] (EnvConfig.state_obs): tcp position (3), gripper opening (1), source object position (3), target
# object position (3), source minus tcp (3): what a state-based policy needs to reach, grasp and place.
STATE_DIM = 13
# "success": SIMPLER's sparse 0/1 success, what the stages and evals read. "reach_grasp": dense, for RL:
# 1 - tanh(5 * |tcp - source|) (Playground's pick-cube shaping) plus 1 while both fingers grasp the source.
REWARDS = ("success", "reach_grasp")
REACH_SHARPNESS = 5.0  # 1/m: the reach term is 0.24 at 20 cm (about the home pose's distance), 0.76 at 5 cm


@dataclass(frozen=True)
class EnvConfig:
    image_size: int = 64
    render: bool = True
    shadows: bool = False
    control_hz: float = 5.0
    physics: PhysicsConfig = field(default_factory=PhysicsConfig)
    limits: ControlLimits = field(default_factory=ControlLimits)
    home_tcp: tuple[float, float, float] = (0.22, 0.0, 0.16)
    # None: one model holding every task's objects (one compile, mixed-task batches). A tuple of task names: a
    # model with only those tasks' objects, which steps faster (benchmarks/RESULTS.md) but serves only those tasks.
    tasks: tuple[str, ...] | None = None
    # What `reset(rng)` draws: a task uniformly from `tasks` (every task for None), an episode of the 24-episode grid
    # uniformly (GRID reads it), and this variant and embodiment. `reset_to` takes all four explicitly.
    variant: str = "random"
    embodiment: int = 0
    reward: str = "success"  # one of REWARDS
    state_obs: bool = False  # add obs["state"] (STATE_DIM floats) for state-based policies

    def __post_init__(self):
        unknown = [t for t in self.tasks or () if t not in T.TASK_INDEX]
        if unknown:
            raise ValueError(f"env.tasks: unknown task(s) {unknown}; expected names from {list(T.TASK_INDEX)}")
        if self.variant not in T.VARIANTS:
            raise ValueError(f"env.variant: expected one of {list(T.VARIANTS)}, got {self.variant!r}")
        if self.embodiment not in (0, 1):
            raise ValueError(f"env.embodiment: expected 0 (arm) or 1 (floating hand), got {self.embodiment!r}")
        if self.reward not in REWARDS:
            raise ValueError(f"env.reward: expected one of {REWARDS}, got {self.reward!r}")


# What `begin`, `advance` and every reader of `State.data` use of the physics state: an `mjx.Data`, or the same
# fields filled from MuJoCo C (`native.NativeData`) or from MuJoCo Warp (`warp.WarpData`).
PhysicsData = Any


@struct.dataclass
class State:
    data: PhysicsData
    obs: dict[str, Array]
    reward: Float[Array, ""]
    done: Float[Array, ""]
    metrics: dict[str, Array]
    info: dict[str, Any]


@struct.dataclass
class Start:
    """An episode before any physics: its layout and the inputs of its first physics state."""

    layout: T.Layout
    rng: Array  # the episode's key after the layout draw
    target_pos: Float[Array, "3"]
    target_rot: Float[Array, "3 3"]
    arm_target: Float[Array, "6"]  # the arm joints of the home pose (the `ik` controller's first targets)
    qpos: Float[Array, " nq"]
    ctrl: Float[Array, " nu"]


def _yaw_quat(yaw):
    return jnp.array([jnp.cos(yaw / 2), 0.0, 0.0, jnp.sin(yaw / 2)])


class BridgeEnv:
    """The Bridge tasks in one model; `task` is an argument of `reset_to`, so one compiled step serves them all.

    With `EnvConfig.tasks` the model holds only those tasks' objects; `reset_to` must then be given one of them
    (`reset` draws only those).
    """

    backend = "mjx"  # brax's `Env.backend`: which physics steps `State.data`

    def __init__(self, cfg: EnvConfig = EnvConfig()):
        self.cfg = cfg
        self.objects = T.scene_objects(cfg.tasks)
        self.mj_model = mujoco.MjModel.from_xml_string(scene_xml(cfg.physics, self.objects))
        self.mjx_model = mjx.put_model(self.mj_model, impl="jax")
        m = self.mj_model
        self._n_substeps = int(round(1.0 / cfg.control_hz / m.opt.timestep))
        self.reset_tasks = np.array([T.TASK_INDEX[t] for t in cfg.tasks or T.TASK_INDEX], np.int32)
        # Indexed by OBJECTS order in every model; an object the model lacks maps to the world body (never moves)
        # and to qpos address -1 (nothing to place).
        self.present = np.array([o.name in self.objects for o in OBJECTS])
        self.object_body = np.array([m.body(o.name).id if p else 0 for o, p in zip(OBJECTS, self.present, strict=True)])
        self.object_qpos = np.array(
            [m.jnt_qposadr[m.joint(o.name).id] if p else -1 for o, p in zip(OBJECTS, self.present, strict=True)]
        )
        self.tcp_site = m.site("tcp").id
        self.finger_qpos = m.jnt_qposadr[m.joint("left_finger").id]
        self.arm = ik.ArmIndex.build(m, ARM_JOINTS)
        self.uses_ik = cfg.physics.controller == "ik"
        self.renderer = RayCaster(m, cfg.image_size, cfg.image_size, groups=RENDER_GROUPS, shadows=cfg.shadows)
        geom_object = -np.ones(m.ngeom, np.int32)
        for i, o in enumerate(OBJECTS):
            if self.present[i]:
                geom_object[[m.geom(g).id for g in object_collision_geoms(o.name)]] = i
        self.tables = MetricTables.build(m, geom_object, self.object_body)
        self.object_geoms = [
            np.where(m.geom_bodyid == b)[0] if p else np.zeros(0, int)
            for b, p in zip(self.object_body, self.present, strict=True)
        ]
        self.home_qpos = self._settle_home()
        hand_bodies = [m.body(b).id for b in ("gripper_link", "left_finger_link", "right_finger_link")]
        robot = np.isin(m.geom_bodyid, [m.body(b).id for b in ROBOT_BODIES])
        self.hand_geoms = np.where(np.isin(m.geom_bodyid, hand_bodies))[0]
        self.arm_geoms = np.where(robot & ~np.isin(m.geom_bodyid, hand_bodies))[0]

    # ------------------------------------------------------------------ set-up (host side, once)
    def _settle_home(self) -> np.ndarray:
        """Arm joints that put the TCP at `home_tcp`, pointing down: let the weld pull the arm there (native MuJoCo).

        The `ik` model has no weld; its qpos layout is the same, so the weld model settles the pose for both.
        """
        m = mujoco.MjModel.from_xml_string(scene_xml(replace(self.cfg.physics, controller="weld"), self.objects))
        d = mujoco.MjData(m)
        for i in np.flatnonzero(self.present):
            d.qpos[self.object_qpos[i] : self.object_qpos[i] + 3] = park_position(i)
        d.qpos[[m.jnt_qposadr[m.joint(j).id] for j in ARM_JOINTS]] = [0.0, -0.6, 0.9, 0.0, 1.2, 0.0]
        d.mocap_pos[0] = self.cfg.home_tcp
        d.mocap_quat[0] = np.asarray(mat_to_quat(top_down(jnp.float32(0.0))))
        d.ctrl[0] = 0.037
        for _ in range(int(3.0 / m.opt.timestep)):
            mujoco.mj_step(m, d)
        tcp = d.site_xpos[self.tcp_site]
        if np.linalg.norm(tcp - self.cfg.home_tcp) > 0.01:
            raise RuntimeError(f"home pose: the TCP settled at {tcp}, not at {self.cfg.home_tcp}")
        return d.qpos.copy()

    # ------------------------------------------------------------------ the MjxEnv contract's sizes and rates
    @property
    def action_size(self) -> int:
        return ACTION_DIM

    @property
    def observation_size(self) -> dict[str, tuple[int, ...]]:
        """Each observation's shape, from `reset`'s abstract output (traced, never compiled or run)."""
        obs = jax.eval_shape(self.reset, jax.random.PRNGKey(0)).obs
        return {k: v.shape for k, v in obs.items()}

    @property
    def sim_dt(self) -> float:
        return float(self.mj_model.opt.timestep)

    @property
    def n_substeps(self) -> int:
        return self._n_substeps

    @property
    def dt(self) -> float:
        """The control period: `n_substeps` physics steps (0.2 s at 5 Hz)."""
        return self._n_substeps * self.sim_dt

    @property
    def unwrapped(self) -> BridgeEnv:
        return self

    # ------------------------------------------------------------------ reset / step (pure, jittable)
    def reset(self, rng: Array) -> State:
        """A new episode drawn from the config (`draw`): what brax's wrappers and `jax.vmap` call."""
        return self.reset_to(*self.draw(rng))

    def draw(self, rng: Array) -> tuple[Array, Int[Array, ""], Int[Array, ""], Int[Array, ""], Int[Array, ""]]:
        """`reset_to`'s arguments (key, task, variant, episode, embodiment) for a key, as `EnvConfig` asks."""
        k_draw, k_episode = jax.random.split(rng)
        k_task, k_grid = jax.random.split(k_draw)
        task = jnp.asarray(self.reset_tasks)[jax.random.randint(k_task, (), 0, len(self.reset_tasks))]
        episode = jax.random.randint(k_grid, (), 0, T.EPISODES_PER_GRID)
        variant = jnp.int32(T.VARIANTS[self.cfg.variant])
        return k_episode, task, variant, episode, jnp.int32(self.cfg.embodiment)

    def reset_to(
        self,
        rng: Array,
        task: Int[Array, ""],
        variant: Int[Array, ""] | int = T.GRID,
        episode: Int[Array, ""] = 0,
        embodiment: Int[Array, ""] = 0,
    ) -> State:
        """A new episode of `task` (index into `tasks.TASKS`); see `tasks.sample_layout` for the variants."""
        start = self.initial(rng, task, variant, episode, embodiment)
        return self.begin(start, self._reset_physics(start))

    def _reset_physics(self, start: Start) -> PhysicsData:
        """The physics state of an episode's first step: poses and contacts (`warp.WarpEnv` runs its own pass)."""
        m = self.mjx_model
        data = mjx.make_data(m).replace(**self.initial_inputs(start))
        # Objects are placed resting on their supports (1 mm above), so no settling period is simulated. Poses and
        # contacts are what `begin` reads (metrics, pixels); the first `step` runs the forward dynamics itself, so
        # the constraint solve of a full `mjx.forward` here would only warm-start it, for twice the compile time.
        return mjx.collision(m, mjx.com_pos(m, mjx.kinematics(m, data)))

    def step(self, state: State, action: Float[Array, "7"]) -> State:
        """One 5 Hz control step: move the TCP target by the action (weld or IK), run the physics substeps, observe."""
        info, command = self.command(state, action)
        data = self._physics(state.data.replace(**command))
        # MJX has no counterpart of MuJoCo C's reset of an unstable simulation (`mj_checkAcc`): a world whose
        # contacts blow up turns non-finite for good (seen on GPUs, where reductions are not ordered). Such a world
        # keeps its last finite physics state and its episode is flagged `diverged` and done, so NaN never reaches
        # observations, rewards or recorded actions.
        ok = self._physics_ok(data)
        data = jax.tree.map(lambda new, old: jnp.where(ok, new, old), data, state.data)
        info["diverged"] = info["diverged"] | ~ok
        return self.advance(state, info, data)

    def _physics_ok(self, data: PhysicsData) -> Bool[Array, ""]:
        """Whether a control period's physics state can be kept (finite; `warp.WarpEnv` adds its buffer check)."""
        return jnp.all(jnp.isfinite(data.qpos)) & jnp.all(jnp.isfinite(data.qvel))

    def _ik_data(self, data: PhysicsData) -> mjx.Data:
        """The `mjx.Data` the `ik` controller solves on (`warp.WarpEnv` builds one from its view)."""
        return data

    # The pieces of `reset_to` and `step` around the physics, so that another engine (`native.py`: MuJoCo C; `warp.py`:
    # MuJoCo Warp) can run the physics between them and every bit of task logic stays here.
    def initial(
        self,
        rng: Array,
        task: Int[Array, ""],
        variant: Int[Array, ""] | int = T.GRID,
        episode: Int[Array, ""] = 0,
        embodiment: Int[Array, ""] = 0,
    ) -> Start:
        """The episode's layout and its first physics inputs (qpos, ctrl, mocap pose), before any physics."""
        key_layout, key_next = jax.random.split(rng)
        layout = T.sample_layout(key_layout, task, variant, episode, embodiment)
        qpos = jnp.asarray(self.home_qpos)
        src, tgt = jnp.asarray(T.SOURCE)[layout.task], jnp.asarray(T.TARGET)[layout.task]
        for i, spec in enumerate(OBJECTS):
            if not self.present[i]:
                continue
            z = spec.half_extents[2] + 0.001
            pose = jnp.where(
                i == src,
                jnp.concatenate([layout.source_pose[:2], jnp.array([z]), _yaw_quat(layout.source_pose[2])]),
                jnp.where(
                    i == tgt,
                    jnp.concatenate([layout.target_pose[:2], jnp.array([z]), _yaw_quat(layout.target_pose[2])]),
                    jnp.concatenate([jnp.asarray(park_position(i), jnp.float32), jnp.array([1.0, 0, 0, 0])]),
                ),
            )
            qpos = qpos.at[self.object_qpos[i] : self.object_qpos[i] + 7].set(pose)
        target_pos = jnp.asarray(self.cfg.home_tcp, jnp.float32)
        target_rot = top_down(jnp.float32(0.0))
        arm_target = qpos[self.arm.qpos]
        ctrl = jnp.concatenate([jnp.array([0.037]), arm_target]) if self.uses_ik else jnp.array([0.037])
        return Start(layout, key_next, target_pos, target_rot, arm_target, qpos, ctrl)

    @staticmethod
    def initial_inputs(start: Start) -> dict[str, Array]:
        """The physics inputs of an episode's first state (`qpos`, `ctrl`, the mocap target pose)."""
        return {
            "qpos": start.qpos,
            "ctrl": start.ctrl,
            "mocap_pos": start.target_pos[None],
            "mocap_quat": mat_to_quat(start.target_rot)[None],
        }

    def begin(self, start: Start, data: PhysicsData) -> State:
        """The first `State` of an episode from the physics state of `start`'s inputs after a forward pass."""
        settled = data.xpos[self.object_body]
        layout = start.layout
        info = {
            "layout": layout,
            "step": jnp.int32(0),
            "target_pos": start.target_pos,
            "target_rot": start.target_rot,
            **({"arm_target": start.arm_target} if self.uses_ik else {}),
            "settled_pos": settled,
            "grasp_run": jnp.int32(0),
            "first_success": jnp.int32(-1),
            "diverged": jnp.bool_(False),  # the physics went non-finite (`step`); MuJoCo C resets such a world itself
            "rng": start.rng,
        }
        metrics = step_metrics(self.tables, data, layout, settled, jnp.int32(0))
        del metrics["grasp_run"]  # a counter, kept in info: every metric is a float brax can sum over an episode
        metrics["diverged"] = jnp.float32(0.0)
        # SIMPLER keeps only the grasp stats ever-true; moved_correct/-wrong are read at the final step
        info["ever"] = {k: metrics[k] for k in ("grasp", "consecutive_grasp")}
        zero = jnp.float32(0.0)
        return State(data, self._observe(data, layout), zero, zero, metrics, info)

    def command(self, state: State, action: Float[Array, "7"]) -> tuple[dict[str, Any], dict[str, Array]]:
        """(the new info, the physics inputs to hold over the control period) for `action`: the step before physics."""
        info = dict(state.info)
        finite = jnp.all(jnp.isfinite(action))
        action = jnp.where(finite, action, jnp.zeros(ACTION_DIM).at[6].set(1.0))  # see `check_action`
        pos, rot, finger = apply_action(info["target_pos"], info["target_rot"], action, self.cfg.limits)
        info.update(target_pos=pos, target_rot=rot)
        if self.uses_ik:  # joint targets for the new pose, warm-started from the last ones
            q = ik.solve(self.mjx_model, self._ik_data(state.data), self.arm, info["arm_target"], pos, rot)
            info["arm_target"] = q
            return info, {"ctrl": jnp.concatenate([finger[None], q])}
        return info, {"mocap_pos": pos[None], "mocap_quat": mat_to_quat(rot)[None], "ctrl": finger[None]}

    def advance(self, state: State, info: dict[str, Any], data: PhysicsData) -> State:
        """The state after the control period's physics (`data`): metrics, episode bookkeeping, observation."""
        info = dict(info)
        step = info["step"] + 1
        layout = info["layout"]
        metrics = step_metrics(self.tables, data, layout, info["settled_pos"], info["grasp_run"])
        grasp_run = metrics.pop("grasp_run")
        metrics["diverged"] = info["diverged"].astype(jnp.float32)
        success = metrics["success"]
        info.update(
            step=step,
            grasp_run=grasp_run,
            first_success=jnp.where((info["first_success"] < 0) & (success > 0), step, info["first_success"]),
            ever={k: jnp.maximum(v, metrics[k]) for k, v in info["ever"].items()},
        )
        done = ((step >= jnp.asarray(T.TASK_MAX_STEPS)[layout.task]) | info["diverged"]).astype(jnp.float32)
        return state.replace(
            data=data,
            obs=self._observe(data, layout),
            reward=self.step_reward(data, layout, metrics),
            done=done,
            # keys a wrapper added (brax's EvalWrapper: "reward") keep their place: a scan's carry keeps its structure
            metrics={**state.metrics, **metrics},
            info=info,
        )

    def _physics(self, data: mjx.Data) -> mjx.Data:
        return jax.lax.scan(lambda d, _: (mjx.step(self.mjx_model, d), None), data, None, length=self._n_substeps)[0]

    def _objects(self, data: PhysicsData, layout: T.Layout) -> tuple[Float[Array, "3"], Float[Array, "3"]]:
        """The (source, target) objects' positions: their bodies' frames."""
        body = jnp.asarray(self.object_body)
        return data.xpos[body[jnp.asarray(T.SOURCE)[layout.task]]], data.xpos[body[jnp.asarray(T.TARGET)[layout.task]]]

    def step_reward(self, data: PhysicsData, layout: T.Layout, metrics: dict[str, Array]) -> Float[Array, ""]:
        """The reward `EnvConfig.reward` names, for the state after a step (`metrics` are its `step_metrics`)."""
        if self.cfg.reward == "success":
            return metrics["success"]
        source, _ = self._objects(data, layout)
        reach = 1.0 - jnp.tanh(REACH_SHARPNESS * jnp.linalg.norm(source - data.site_xpos[self.tcp_site]))
        return (reach + metrics["grasp"]).astype(jnp.float32)

    def _observe(self, data: mjx.Data, layout: T.Layout) -> dict[str, Array]:
        opening = (data.qpos[self.finger_qpos] - 0.015) / 0.022
        tcp = data.site_xpos[self.tcp_site]
        proprio = jnp.concatenate([tcp, mat_to_quat(data.site_xmat[self.tcp_site].reshape(3, 3)), opening[None]])
        obs = {"proprio": proprio.astype(jnp.float32)}
        if self.cfg.state_obs:
            source, target = self._objects(data, layout)
            obs["state"] = jnp.concatenate([tcp, opening[None], source, target, source - tcp]).astype(jnp.float32)
        if self.cfg.render:
            obs["image"] = self.render(data, layout)[0]
        return obs

    def geom_rgb(self, layout: T.Layout) -> Float[Array, "ngeom 3"]:
        rgb = self.renderer.default_rgb
        for i, idx in enumerate(self.object_geoms):
            rgb = rgb.at[idx].multiply(layout.tint[i])
        hand = layout.embodiment == 1
        rgb = rgb.at[self.hand_geoms].set(jnp.where(hand, jnp.asarray(HAND_RGB), rgb[self.hand_geoms]))
        return jnp.clip(rgb, 0.0, 1.0)

    def render(self, data: mjx.Data, layout: T.Layout):
        """(rgb uint8 [H, W, 3], depth [H, W], segmentation [H, W]) from the layout's camera.

        The floating-hand embodiment is the same gripper drawn skin-coloured with the arm hidden: the arm has no
        contact pairs with the objects, so what the camera sees is a two-finger hand moving without an arm.
        """
        camera = Camera(layout.camera_pos, layout.camera_target, jnp.float32(45.0))
        visible = jnp.ones(self.mj_model.ngeom, bool).at[self.arm_geoms].set(layout.embodiment != 1)
        return self.renderer.render(
            data.geom_xpos, data.geom_xmat, camera, layout.light_dir, self.geom_rgb(layout), visible
        )


def check_action(action: np.ndarray | Array, batch: int | None = None) -> np.ndarray:
    """Refuse actions that are not finite float [..., 7] on the host, before they reach the jitted step.

    Inside the jit a non-finite action is replaced by "hold still, open", so physics never sees NaN; this check is
    what tells the caller.
    """
    a = np.asarray(action)
    if a.ndim < 1 or a.shape[-1] != ACTION_DIM or (batch is not None and a.shape != (batch, ACTION_DIM)):
        want = f"[{batch}, 7]" if batch is not None else "[..., 7]"
        raise ValueError(f"action: expected shape {want} (dx dy dz droll dpitch dyaw gripper), got {a.shape}")
    if not np.issubdtype(a.dtype, np.floating):
        raise ValueError(f"action: expected floats, got dtype {a.dtype}")
    bad = np.argwhere(~np.isfinite(a))
    if bad.size:
        raise ValueError(f"action: non-finite value {a[tuple(bad[0])]} at index {tuple(int(i) for i in bad[0])}")
    return a.astype(np.float32)
