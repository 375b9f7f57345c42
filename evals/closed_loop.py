"""Closed-loop evaluation on the four SIMPLER Bridge tasks, entirely on device.

Policy inference, chunk execution, physics, rendering and metrics run in one jitted `lax.scan` over control steps,
over a batch of `num_envs` episodes at once (each episode one MJX world). A policy returns a chunk of actions; the
first `execute` of them are executed, then it is asked again (SIMPLER/ViPRA: execute 7 of 14; 14: open loop). The
call is a `lax.cond` on the step counter, so a chunk is computed only on replanning steps. With native physics
(`LoopConfig.backend="native"`, MuJoCo C on CPU threads) the scan becomes a host loop around the C substeps, with
the policy, metrics and rendering in two jitted calls per control step (the same code as the scan's body). With
`backend="warp"` the env is `warp.WarpEnv` (MuJoCo Warp's kernels) and the loop is the MJX one, one jitted scan.

Episodes are described on the host (`plan_episodes`: SIMPLER's 24-episode grid per task x k seeds, plus the
randomised and held-out variants), sorted by horizon (60 steps, 120 for the eggplant), cut into batches and run in
segments of `segment` control steps; every batch and segment has the same shapes, so the loop compiles once.
Each episode has its own PRNG key (layout for the random variants, the policy's noise), so its trajectory does not
depend on which batch it lands in. What comes back per episode are the per-step metrics (success, grasp,
moved-correct/-wrong object, and the funnel's reach and lift tests), the executed actions, the proprio each was
chosen in, which steps replanned, with `LoopConfig.expert` the scripted expert's action in the state of each
replan (`expert_lib.query`) and, for the first `record` episodes of each batch, the frames; `evals.scoring` turns
them into SIMPLER's episode metrics, the funnel and the expert agreement.
"""

from __future__ import annotations

import math
import time
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any, Protocol

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct
from jaxtyping import Array, Float, Int, UInt8

from vipra_jax.envs import expert as expert_lib
from vipra_jax.envs import tasks as T
from vipra_jax.envs.bridge_env import ACTION_DIM, PROPRIO_DIM, BridgeEnv, State
from vipra_jax.envs.metrics import funnel_step
from vipra_jax.envs.native import NativeEnv, check_backend, host_scan
from vipra_jax.envs.warp import WarpEnv
from vipra_jax.models import batch as batch_lib

STEP_METRICS = ("success", "src_on_target", "grasp", "moved_correct", "moved_wrong", "diverged")
FUNNEL_STEPS = ("reach", "lift")  # the funnel's own per-step tests (`vipra_jax.envs.metrics.funnel_step`)


@struct.dataclass
class LoopObservation:
    """What a chunk policy sees at a replanning step (batched over episodes): the loop's view, with the privileged
    state; a model reads `vipra_jax.models.batch.Observation`, which `PolicyAdapter` makes from it."""

    frames: UInt8[Array, "B 2 H W 3"] | None  # frames t-1 and t (t-1 = t at the first step); None without pixels
    proprio: Float[Array, "B 8"]
    text: batch_lib.Text | None  # the policy's text rows of each episode's instruction (`ChunkPolicy.text`)
    step: Int[Array, ""]  # control step t
    keys: Array  # [B] one key per episode for this call
    state: State  # the privileged simulator state: only scripted policies may read it


class ChunkPolicy(Protocol):
    """A batched policy the loop can run: `__call__` is traced inside the jitted scan."""

    horizon: int  # actions per chunk

    def weights(self) -> Any:
        """Arrays `__call__` reads, passed to the jit as an argument (never closed over)."""

    def text(self, instructions: Sequence[str]) -> batch_lib.Text | None:
        """Host-side per-episode text rows (None for policies that ignore the instruction)."""

    def init(self, keys: Array, states: State) -> Any:
        """The policy's own carry for a batch of freshly reset episodes."""

    def __call__(self, weights: Any, obs: LoopObservation, carry: Any) -> tuple[Float[Array, "B horizon 7"], Any]:
        """An action chunk per episode and the new carry."""


# ---------------------------------------------------------------------------------------------- episode plan
@dataclass(frozen=True)
class EpisodeSpec:
    task: int  # index into tasks.TASKS
    variant: int  # tasks.GRID / RANDOM / HELD_OUT
    episode: int  # grid episode id (0..23) or the index of a random draw
    repeat: int  # 0..k-1: the k-th evaluation of this episode (another policy seed; another draw off the grid)
    horizon: int  # control steps; success is read at the last one

    def key(self, seed: int) -> Array:
        k = jax.random.PRNGKey(seed)
        for v in (self.variant, self.task, self.episode, self.repeat):
            k = jax.random.fold_in(k, v)
        return k


def plan_episodes(
    tasks: Sequence[str], variants: Sequence[str], episodes: int, repeats: int, max_steps: int = 0
) -> list[EpisodeSpec]:
    """Every (task, variant, episode, repeat): `episodes` per task and variant (grid ids cycle through 0..23).

    Horizons are SIMPLER's (60 steps, eggplant 120), or at most `max_steps` where that is > 0.
    """
    unknown = [t for t in tasks if t not in T.TASK_INDEX] + [v for v in variants if v not in T.VARIANTS]
    if unknown:
        raise ValueError(
            f"eval: unknown task/variant {unknown}; tasks {list(T.TASK_INDEX)}, variants {list(T.VARIANTS)}"
        )
    if episodes < 1 or repeats < 1 or max_steps < 0:
        raise ValueError(f"eval: episodes ({episodes}) and seeds ({repeats}) must be >= 1, max_steps >= 0")

    def horizon(t: str) -> int:
        h = int(T.TASK_MAX_STEPS[T.TASK_INDEX[t]])
        return min(h, max_steps) if max_steps else h

    return [
        EpisodeSpec(T.TASK_INDEX[t], T.VARIANTS[v], e, r, horizon(t))
        for v in variants
        for t in tasks
        for r in range(repeats)
        for e in range(episodes)
    ]


# ---------------------------------------------------------------------------------------------- the jitted loop
@struct.dataclass
class Loop:
    env: State  # [B]
    prev_image: Array | None  # [B, H, W, 3]
    chunk: Float[Array, "B horizon 7"]
    carry: Any
    step: Int[Array, ""]
    keys: Array  # [B]
    text: batch_lib.Text | None


@dataclass(frozen=True)
class LoopConfig:
    execute: int = 7  # actions executed per chunk before replanning (a traced argument: no recompile)
    segment: int = 60  # control steps per compiled call
    record: int = 2  # episodes per batch whose frames are returned
    # physics: "mjx" or "warp" (MuJoCo Warp) inside the jitted scan, "native" (MuJoCo C between jitted halves)
    backend: str = "mjx"
    threads: int = 0  # native: worker threads (0: every CPU core)
    reach_distance: float = 0.03  # funnel: TCP to the source's centre of mass, m (`eval.reach_distance`)
    lift_height: float = 0.02  # funnel: source above where it settled while grasped, m (`eval.lift_height`)
    expert: bool = False  # record the scripted expert's action at every replan (`eval.expert_actions`)


class ClosedLoop:
    """`reset` and `segment` for one env and policy, each jitted once (for any `execute`).

    With `backend="native"` they keep their signatures and results' shapes, but run on the host: `segment` is a
    loop over control steps of a jitted pre-step (policy, action -> physics inputs), the substeps in MuJoCo C and
    a jitted post-step (metrics, rendering, records), all sharing the MJX path's code.
    """

    def __init__(
        self,
        env: BridgeEnv,
        policy: ChunkPolicy,
        segment: int,
        record: int,
        backend: str = "mjx",
        threads: int = 0,
        *,
        funnel: tuple[float, float] = (0.03, 0.02),
        expert: bool = False,
    ):
        """`funnel`: (reach distance, lift height) of the funnel's tests; `expert`: record the scripted expert's
        action (`expert_lib.query`) in the state of every replan, beside the policy's first executed one."""
        if segment < 1 or record < 0:
            raise ValueError(f"eval: segment_steps ({segment}) must be >= 1 and record ({record}) >= 0")
        check_backend(backend, env.cfg.physics.controller)
        if backend == "warp" and not isinstance(env, WarpEnv):
            env = WarpEnv(env.cfg)  # the same env on MuJoCo Warp
        self.env, self.policy, self.length, self.record = env, policy, segment, record
        self.backend, self.threads = backend, threads
        self.funnel, self.expert = funnel, expert
        if backend in ("mjx", "warp"):
            self.reset = jax.jit(self._reset)
            self.segment = jax.jit(self._segment)
        else:
            self.natives: dict[int, NativeEnv] = {}  # one batch of C worlds per batch size
            self._native_start = jax.jit(self._native_initial)
            self._native_loop = jax.jit(self._loop)
            self._native_decide = jax.jit(self._native_pre)
            self._native_settle = jax.jit(self._native_post)
            self.reset = self._native_reset
            self.segment = self._native_segment

    def _keys(self, keys):
        return jax.vmap(lambda k: jax.random.split(k, 3))(keys).transpose(1, 0, 2)

    def _reset(self, keys, task, variant, episode, text) -> Loop:
        k_env, k_pol, k_run = self._keys(keys)
        states = jax.vmap(self.env.reset_to)(k_env, task, variant, episode)
        return self._loop(states, k_pol, k_run, text)

    def _loop(self, states, k_pol, k_run, text) -> Loop:
        b = states.reward.shape[0]
        return Loop(
            env=states,
            prev_image=states.obs.get("image"),
            chunk=jnp.zeros((b, self.policy.horizon, ACTION_DIM), jnp.float32),
            carry=self.policy.init(k_pol, states),
            step=jnp.int32(0),
            keys=k_run,
            text=text,
        )

    def _choose(self, weights, ls: Loop, execute):
        """The step's action: a new chunk from the policy on replanning steps, else the next one of the chunk."""
        policy = self.policy
        image = ls.env.obs.get("image")
        offset = ls.step % execute

        def replan(ls):
            frames = None if image is None else jnp.stack([ls.prev_image, image], axis=1)
            keys = jax.vmap(lambda k: jax.random.fold_in(k, ls.step))(ls.keys)
            obs = LoopObservation(frames, ls.env.obs["proprio"], ls.text, ls.step, keys, ls.env)
            chunk, carry = policy(weights, obs, ls.carry)
            return chunk.astype(jnp.float32), carry, self._expert_action(ls.env)

        def keep(ls):
            return ls.chunk, ls.carry, jnp.zeros((ls.chunk.shape[0], ACTION_DIM), jnp.float32)

        chunk, carry, expert = jax.lax.cond(offset == 0, replan, keep, ls)
        action = chunk[:, offset]
        return image, offset, chunk, carry, (action, expert)

    def _expert_action(self, env: State) -> Float[Array, "B 7"]:
        """The noise-free scripted expert's action in each world's state (zeros unless `expert`)."""
        if not self.expert:
            return jnp.zeros((env.reward.shape[0], ACTION_DIM), jnp.float32)
        body, tcp = self.env.object_body, self.env.tcp_site
        return jax.vmap(lambda s: expert_lib.query(s, body, tcp))(env).astype(jnp.float32)

    def _funnel(self, env: State) -> dict[str, Array]:
        tables, site = self.env.tables, self.env.tcp_site
        reach, lift = self.funnel

        def one(s: State):
            tcp = s.data.site_xpos[site]
            return funnel_step(
                tables, s.data, s.info["layout"], s.info["settled_pos"], s.metrics["grasp"], tcp, reach, lift
            )

        return jax.vmap(one)(env)

    def _finish(self, ls: Loop, env: State, image, offset, chunk, carry, actions):
        """The next loop state and the step's record, once the env has stepped."""
        action, expert = actions
        record = {k: env.metrics[k] for k in STEP_METRICS}
        record.update(self._funnel(env))
        if self.expert:
            record["expert_action"] = expert
        record["action"] = action
        record["proprio"] = ls.env.obs["proprio"]  # the state the action was chosen in (replay checks)
        record["replan"] = offset == 0
        if image is not None and self.record:
            record["image"] = image[: self.record]  # the observation the action was chosen from
        nxt = ls.replace(
            env=env,
            prev_image=image,
            chunk=chunk,
            carry=carry,
            step=ls.step + 1,
        )
        return nxt, record

    def _segment(self, weights, loop: Loop, execute: Int[Array, ""]):
        def one_step(ls: Loop, _):
            image, offset, chunk, carry, actions = self._choose(weights, ls, execute)
            env = jax.vmap(self.env.step)(ls.env, actions[0])
            return self._finish(ls, env, image, offset, chunk, carry, actions)

        return jax.lax.scan(one_step, loop, None, length=self.length)

    # ------------------------------------------------------------------ native physics: the same steps, host loop
    def _native(self, batch: int) -> NativeEnv:
        if batch not in self.natives:
            self.natives[batch] = NativeEnv(self.env, batch, self.threads)
        return self.natives[batch]

    def _native_initial(self, keys, task, variant, episode):
        k_env, k_pol, k_run = self._keys(keys)
        start, inputs = jax.vmap(self._native(task.shape[0]).initial)(
            k_env, task, variant, episode, jnp.zeros_like(task)
        )
        return start, inputs, k_pol, k_run

    def _native_reset(self, keys, task, variant, episode, text) -> Loop:
        start, inputs, k_pol, k_run = self._native_start(keys, task, variant, episode)
        states = self._native(task.shape[0]).begin(start, inputs)
        return self._native_loop(states, k_pol, k_run, text)

    def _native_pre(self, weights, ls: Loop, execute):
        image, offset, chunk, carry, actions = self._choose(weights, ls, execute)
        info, command = jax.vmap(self.env.command)(ls.env, actions[0])
        return (ls, info, image, offset, chunk, carry, actions), command

    def _native_post(self, c, data):
        ls, info, *rest = c
        env = jax.vmap(self.env.advance)(ls.env, info, data)
        return self._finish(ls, env, *rest)

    def _native_segment(self, weights, loop: Loop, execute: Int[Array, ""]):
        native = self._native(loop.env.reward.shape[0])
        return host_scan(
            lambda ls: self._native_decide(weights, ls, execute), native.physics, self._native_settle, loop, self.length
        )


# ---------------------------------------------------------------------------------------------- the host driver
@dataclass
class Rollouts:
    """Per-episode records of an evaluation (numpy). Steps past an episode's horizon are cut off (zeros)."""

    specs: list[EpisodeSpec]
    horizon: Int[np.ndarray, " E"]
    steps: dict[str, Float[np.ndarray, "E T"]]  # STEP_METRICS
    actions: Float[np.ndarray, "E T 7"]
    proprio: Float[np.ndarray, "E T 8"]  # before each action: TCP position, quaternion, gripper opening
    policy_calls: Int[np.ndarray, " E"]  # chunks computed within the episode's horizon
    frames: dict[int, UInt8[np.ndarray, "T H W 3"]]  # episode index -> its frames (recorded episodes only)
    timing: dict[str, float]
    replan: Float[np.ndarray, "E T"] | None = None  # 1 where the policy was asked for a chunk
    expert_actions: Float[np.ndarray, "E T 7"] | None = None  # the expert's action at each replan (`LoopConfig.expert`)
    # each episode's layout at reset, robot frame: [source, target] x [x, y, yaw] (where the failures happen)
    poses: Float[np.ndarray, "E 2 3"] | None = None


def evaluate(
    env: BridgeEnv,
    policy: ChunkPolicy,
    specs: Sequence[EpisodeSpec],
    *,
    seed: int,
    num_envs: int,
    loop: LoopConfig = LoopConfig(),
    closed_loop: ClosedLoop | None = None,
    log=None,
) -> Rollouts:
    """Run every episode of `specs` closed-loop, `num_envs` at a time; results in the order of `specs`.

    Pass `closed_loop` (built for this env and policy type, with `loop`'s segment and record) to reuse its compiled
    functions across calls with other weights or another `execute`.
    """
    specs = list(specs)
    if not specs:
        raise ValueError("eval: no episodes to run")
    if num_envs < 1:
        raise ValueError(f"eval.num_envs: expected >= 1, got {num_envs}")
    if not 1 <= loop.execute <= policy.horizon:
        raise ValueError(f"eval.execute_steps: {loop.execute} is not in 1..{policy.horizon} (the policy's chunk)")
    cl = closed_loop or ClosedLoop(
        env,
        policy,
        loop.segment,
        loop.record,
        loop.backend,
        loop.threads,
        funnel=(loop.reach_distance, loop.lift_height),
        expert=loop.expert,
    )
    execute = jnp.int32(loop.execute)
    weights = policy.weights()
    order = sorted(range(len(specs)), key=lambda i: (specs[i].horizon, i))  # batches of one horizon where possible
    t_max = max(s.horizon for s in specs)
    n = len(specs)
    horizon = np.array([s.horizon for s in specs], np.int32)
    steps = {k: np.zeros((n, t_max), np.float32) for k in (*STEP_METRICS, *FUNNEL_STEPS)}
    replan = np.zeros((n, t_max), np.float32)
    expert = np.zeros((n, t_max, ACTION_DIM), np.float32) if cl.expert else None
    actions = np.zeros((n, t_max, ACTION_DIM), np.float32)
    proprio = np.zeros((n, t_max, PROPRIO_DIM), np.float32)
    calls = np.zeros(n, np.int32)
    poses = np.zeros((n, 2, 3), np.float32)
    frames: dict[int, np.ndarray] = {}
    # the first batch's time includes compiling; throughput is measured over the later batches only
    timing = {"first_batch_seconds": 0.0, "run_seconds": 0.0, "env_steps": 0, "batches": 0}
    instructions = [t.instruction for t in T.TASKS]
    as_i32 = lambda xs: jnp.asarray(np.array(xs, np.int32))  # noqa: E731
    for start in range(0, n, num_envs):
        idx = order[start : start + num_envs]
        real = len(idx)
        idx = [idx[j] for j in record_first(real, cl.record)]  # recorded worlds spread over the batch's tasks
        idx = idx + [idx[-1]] * (num_envs - real)  # pad the last batch with copies (results discarded)
        batch = [specs[i] for i in idx]
        keys = jnp.stack([s.key(seed) for s in batch])
        text = jax.tree.map(jnp.asarray, policy.text([instructions[s.task] for s in batch]))
        tic = time.perf_counter()
        tasks, variants = as_i32([s.task for s in batch]), as_i32([s.variant for s in batch])
        state = cl.reset(keys, tasks, variants, as_i32([s.episode for s in batch]), text)
        layout = state.env.info["layout"]
        b_poses = np.stack(jax.device_get((layout.source_pose, layout.target_pose)), axis=1)  # [B, 2, 3]
        b_horizon = max(s.horizon for s in batch)
        records = []
        for _ in range(math.ceil(b_horizon / cl.length)):
            state, rec = cl.segment(weights, state, execute)
            records.append(jax.device_get(rec))
        jax.block_until_ready(state.step)
        elapsed = time.perf_counter() - tic
        first = timing["batches"] == 0
        timing["first_batch_seconds" if first else "run_seconds"] += elapsed
        timing["batches"] += 1
        if not first:
            timing["env_steps"] += num_envs * len(records) * cl.length
        rec = {k: np.concatenate([r[k] for r in records], axis=0) for k in records[0]}  # [T, B, ...]
        for j, i in enumerate(idx[:real]):
            h = specs[i].horizon
            for k in steps:
                steps[k][i, :h] = rec[k][:h, j]
            replan[i, :h] = rec["replan"][:h]  # one flag per step: every world replans together
            if expert is not None:
                expert[i, :h] = rec["expert_action"][:h, j]
            actions[i, :h] = rec["action"][:h, j]
            proprio[i, :h] = rec["proprio"][:h, j]
            calls[i] = int(rec["replan"][:h].sum())
            poses[i] = b_poses[j]
            if "image" in rec and j < cl.record:
                frames[i] = rec["image"][:h, j]
        if log:
            log(f"[eval] batch {timing['batches']}: {real} episodes x {b_horizon} steps in {elapsed:.1f}s")
    if timing["run_seconds"] > 0:
        timing["env_steps_per_second"] = timing["env_steps"] / timing["run_seconds"]
    return Rollouts(specs, horizon, steps, actions, proprio, calls, frames, timing, replan, expert, poses)


def record_first(n: int, record: int) -> list[int]:
    """A batch's order with `record` evenly spaced positions first: the loop records the first `record` worlds,
    and a batch runs its specs task by task, so the first positions alone would show one task's episodes."""
    picks = sorted({(k * n) // record for k in range(min(record, n))}) if record else []
    chosen = set(picks)
    return picks + [j for j in range(n) if j not in chosen]


# ---------------------------------------------------------------------------------------------- policies
class PolicyAdapter:
    """Adapts a runtime `vipra_jax.policy.policy.Policy` (ViPRA-FM/AR, Scratch, the visuomotor baseline) to the
    loop's `ChunkPolicy`: pixels and instruction in (and the proprio, for a policy that reads it)."""

    def __init__(self, policy):
        self.policy = policy
        self.horizon = policy.action.horizon

    def weights(self):
        return self.policy.weights

    def text(self, instructions):
        return self.policy.text_rows(instructions)

    def init(self, keys, states):
        return ()

    def __call__(self, weights, obs: LoopObservation, carry):
        if obs.frames is None:
            raise ValueError("eval: this policy needs pixels; the env was built with render=False")
        # one key per episode, so an episode's sample does not depend on the batch it runs in; the proprio only
        # reaches a policy built to read it (the visuomotor baseline's option)
        proprio = obs.proprio if getattr(self.policy, "reads_proprio", False) else None
        step_obs = batch_lib.Observation(obs.text, images=obs.frames, proprio=proprio)
        return self.policy.chunk(weights, step_obs, obs.keys), carry


class ExpertPolicy:
    """The scripted expert (privileged state) as a chunk policy of one action: run it with execute=1."""

    horizon = 1

    def __init__(self, env: BridgeEnv, noise: float = 1.0):
        self.body, self.tcp, self.noise = env.object_body, env.tcp_site, noise

    def weights(self):
        return ()

    def text(self, instructions):
        return None

    def init(self, keys, states):
        return jax.vmap(lambda k: expert_lib.init(k, self.noise))(keys)

    def __call__(self, weights, obs: LoopObservation, carry):
        action, carry = jax.vmap(lambda s, e: expert_lib.act(s, e, self.body, self.tcp))(obs.state, carry)
        return action[:, None], carry


class ReplayPolicy:
    """Open loop: the chunk at step t is `actions[t : t + horizon]` (the last row repeats past the end)."""

    def __init__(self, actions: Float[np.ndarray, "T 7"], horizon: int):
        self.table = np.asarray(actions, np.float32)
        self.horizon = horizon

    def weights(self):
        return jnp.asarray(self.table)

    def text(self, instructions):
        return None

    def init(self, keys, states):
        return ()

    def __call__(self, table, obs: LoopObservation, carry):
        rows = jnp.minimum(obs.step + jnp.arange(self.horizon), table.shape[0] - 1)
        b = obs.proprio.shape[0]
        return jnp.broadcast_to(table[rows], (b, self.horizon, ACTION_DIM)), carry


def hold_still(horizon: int = 14, length: int = 1) -> ReplayPolicy:
    """The no-op policy: zero deltas, gripper open (`length` rows, to share a compiled loop with a replay)."""
    return ReplayPolicy(np.tile(np.eye(ACTION_DIM, dtype=np.float32)[6], (length, 1)), horizon)
