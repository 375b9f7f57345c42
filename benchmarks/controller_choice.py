"""Weld vs differential-IK end-effector control, judged under the scripted expert (docs/simulation.md).

    python benchmarks/controller_choice.py --episodes 24 --out results.jsonl             # every task's 24-grid
    python benchmarks/controller_choice.py --tasks spoon_on_towel --episodes 4           # a quick CPU look
    python benchmarks/controller_choice.py --controllers weld --backend native           # physics in MuJoCo C
    python benchmarks/controller_choice.py --backend warp --episodes 4                   # MuJoCo Warp (warp-lang)

For each controller (`PhysicsConfig.controller`), the expert runs each task's episodes of one variant (no pixels;
default SIMPLER's grid) and the row reports:
  tracking     |TCP - target| after every control step (mm: mean, p95, max) and the rotation error (rad)
  grasp        episodes whose source object was ever grasped
  stability    of those, the share still held when the expert starts to release (carried, not dropped)
  success      SIMPLER success at the task's final step
"""

from __future__ import annotations

import argparse
import json
import os
import time

os.environ.setdefault("XLA_FLAGS", "--xla_cpu_enable_concurrency_optimized_scheduler=false")

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

from vipra_jax.envs import expert as X  # noqa: E402
from vipra_jax.envs import tasks as T  # noqa: E402
from vipra_jax.envs.bridge_env import BridgeEnv, EnvConfig  # noqa: E402
from vipra_jax.envs.control import rotation_error  # noqa: E402
from vipra_jax.envs.native import BACKENDS, NativeEnv, host_scan  # noqa: E402
from vipra_jax.envs.scene import CONTROLLERS, PhysicsConfig  # noqa: E402
from vipra_jax.envs.warp import WarpEnv  # noqa: E402


def _record(env: BridgeEnv, s, ex) -> dict:
    tcp = s.data.site_xpos[:, env.tcp_site]
    rot = s.data.site_xmat[:, env.tcp_site].reshape(-1, 3, 3)
    return {
        "pos_err": jnp.linalg.norm(tcp - s.info["target_pos"], axis=-1),
        "rot_err": jax.vmap(rotation_error)(rot, s.info["target_rot"]),
        "grasp": s.metrics["grasp"],
        "phase": ex.phase,  # the phase that chose this step's action
        "success": s.reward,
    }


def _act(env: BridgeEnv, s, ex):
    return jax.vmap(lambda s1, e1: X.act(s1, e1, env.object_body, env.tcp_site))(s, ex)


def _start(env: BridgeEnv, task, key):
    k_reset, k_expert = jax.random.split(key)
    experts = jax.vmap(lambda k: X.init(k, 1.0))(jax.random.split(k_expert, task.shape[0]))
    return jax.random.split(k_reset, task.shape[0]), experts


def expert_trace(env: BridgeEnv, task, episode, num_steps: int, variant: int, key):
    """Per-step tracking error, grasp and expert phase of a batch of expert episodes (jit this)."""
    reset_keys, experts = _start(env, task, key)
    states = jax.vmap(lambda k, t, e: env.reset_to(k, t, variant, e))(reset_keys, task, episode)

    def one(c, _):
        s, ex = c
        action, ex_next = _act(env, s, ex)
        s = jax.vmap(env.step)(s, action)
        return (s, ex_next), _record(env, s, ex)

    return jax.lax.scan(one, (states, experts), None, length=num_steps)[1]


def native_expert_trace(env: BridgeEnv, task, episode, num_steps: int, variant: int, key):
    """`expert_trace` with the physics in MuJoCo C (`vipra_jax/envs/native.py`): same keys, layouts, expert."""
    native = NativeEnv(env, task.shape[0])
    reset_keys, experts = jax.jit(_start, static_argnums=0)(env, task, key)
    zeros = jnp.zeros_like(task)
    states = native.reset_to(reset_keys, task, zeros + variant, episode, zeros)

    @jax.jit
    def decide(c):
        s, ex = c
        action, ex_next = _act(env, s, ex)
        info, command = jax.vmap(env.command)(s, action)
        return (s, ex, ex_next, info), command

    @jax.jit
    def settle(c, data):
        s, ex, ex_next, info = c
        s = jax.vmap(env.advance)(s, info, data)
        return (s, ex_next), _record(env, s, ex)

    return host_scan(decide, native.physics, settle, (states, experts), num_steps)[1]


def summarize(trace, task) -> dict:
    trace = {k: np.asarray(v) for k, v in trace.items()}  # [T, B]
    last = np.asarray(T.TASK_MAX_STEPS)[np.asarray(task)] - 1
    b = np.arange(len(task))
    within = np.arange(trace["phase"].shape[0])[:, None] <= last[None]  # steps inside each episode
    pos_mm = 1000 * trace["pos_err"][within]
    grasped = (trace["grasp"] * within).max(0) > 0
    releasing = (trace["phase"] == X.RELEASE) & within
    first_release = np.where(releasing.any(0), releasing.argmax(0), -1)
    held = np.array([r > 0 and trace["grasp"][r - 1, i] > 0 for i, r in enumerate(first_release)])
    return {
        "episodes": len(task),
        "pos_err_mm_mean": float(pos_mm.mean()),
        "pos_err_mm_p95": float(np.percentile(pos_mm, 95)),
        "pos_err_mm_max": float(pos_mm.max()),
        "rot_err_rad_mean": float(trace["rot_err"][within].mean()),
        "grasped": int(grasped.sum()),
        "stability": float(held[grasped].mean()) if grasped.any() else 0.0,
        "success": float(trace["success"][last, b].mean()),
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--controllers", nargs="+", default=list(CONTROLLERS), choices=CONTROLLERS)
    ap.add_argument("--tasks", nargs="+", default=[t.name for t in T.TASKS], choices=[t.name for t in T.TASKS])
    ap.add_argument("--episodes", type=int, default=T.EPISODES_PER_GRID, help="episodes per task (ids 0..N-1)")
    ap.add_argument("--variant", default="grid", choices=list(T.VARIANTS), help="episode layouts (grid: SIMPLER's)")
    ap.add_argument("--backend", default="mjx", choices=BACKENDS, help="physics engine (native: weld only)")
    ap.add_argument("--arm-kp", type=float, default=PhysicsConfig().arm_kp, help="IK position actuator gain")
    ap.add_argument("--out", default=None)
    args = ap.parse_args()
    if args.episodes < 1 or (args.variant == "grid" and args.episodes > T.EPISODES_PER_GRID):
        ap.error(f"--episodes: expected 1..{T.EPISODES_PER_GRID} on the grid, >= 1 otherwise; got {args.episodes}")
    task_ids = [T.TASK_INDEX[n] for n in args.tasks]
    task = jnp.repeat(jnp.array(task_ids), args.episodes)
    episode = jnp.tile(jnp.arange(args.episodes), len(task_ids))
    steps = max(T.TASKS[t].max_steps for t in task_ids)
    device = jax.devices()[0]
    for controller in args.controllers:
        cfg = EnvConfig(render=False, physics=PhysicsConfig(controller=controller, arm_kp=args.arm_kp))
        env = WarpEnv(cfg) if args.backend == "warp" else BridgeEnv(cfg)  # warp: the MJX code path on Warp's kernels
        variant = T.VARIANTS[args.variant]
        if args.backend == "native":
            fn = lambda k, env=env, v=variant: native_expert_trace(env, task, episode, steps, v, k)  # noqa: E731
        else:
            fn = jax.jit(lambda k, env=env, v=variant: expert_trace(env, task, episode, steps, v, k))
        t0 = time.perf_counter()
        trace = jax.device_get(fn(jax.random.PRNGKey(0)))
        seconds = time.perf_counter() - t0
        for t in task_ids:
            sel = np.asarray(task) == t
            row = {
                "bench": "controller",
                "device": f"{device.platform}:{getattr(device, 'device_kind', '')}",
                "controller": controller,
                "backend": args.backend,
                "arm_kp": args.arm_kp if controller == "ik" else None,
                "task": T.TASKS[t].name,
                "variant": args.variant,
                "seconds_with_compile": seconds,
                **summarize({k: v[:, sel] for k, v in trace.items()}, np.asarray(task)[sel]),
            }
            print(json.dumps(row), flush=True)
            if args.out:
                with open(args.out, "a") as f:
                    f.write(json.dumps(row) + "\n")


if __name__ == "__main__":
    main()
