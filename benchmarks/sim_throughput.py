"""Simulation throughput of the MJX Bridge suite (docs/simulation.md): physics, rendering, and both together.

    python benchmarks/sim_throughput.py --physics-worlds 1 8 --render-worlds 8 --env-worlds 8     # CPU (make bench)
    python benchmarks/sim_throughput.py --physics-worlds 1 64 512 1024 4096 --per-task-worlds 4096 \
        --render-worlds 1024 4096 --env-worlds 4096 --sizes 64 128                                 # GPU
    python benchmarks/sim_throughput.py --physics-worlds --render-worlds --env-worlds --eval 240 --expert 64
    python benchmarks/sim_throughput.py --backend native --physics-worlds 8 64 256 --threads 1 2 \
        --render-worlds 8 64 --env-worlds 8 --loop-worlds 8                                    # CPU, MuJoCo C

Rows (one JSON object per line, printed and appended to --out):
  physics      jit(vmap(scan(mjx.step))) on the full four-task scene and on per-task scenes (one model vs per task);
               with --backend native, `NativePhysics.step` (40 mj_step per world on --threads threads, plus the
               copy-out of the fields the JAX code reads) from the randomised layouts of all four tasks; with
               --backend warp, the same jitted scan over MJX's Warp implementation (`impl="warp"`, needs
               `warp-lang`), on the env's model without its distance sensors
  render       the ray caster alone on N worlds
  solver       physics at N worlds for each (timestep, solver iterations) in SOLVER_SWEEP (speed side)
  env          BridgeEnv.step (5 Hz control: substeps + metrics + observation), with and without pixels
               (--backend native: `NativeEnv.step`, the jitted JAX halves around the C substeps; --backend warp:
               `WarpEnv.step`, the MJX env on MuJoCo Warp)
  loop         the closed loop of evals/closed_loop.py (`ClosedLoop.segment`, 64² pixels) with the no-op policy and
               with the scripted expert, for the --backend given (both: --backend mjx native)
  eval         wall time of a four-task x N-episode scripted-expert evaluation (60 steps; eggplant 120), one model
               for all tasks and, with --eval-per-task, one model per task (4 compiles)
  expert       scripted-expert success over each task's 24-episode grid and N randomised episodes
Timings are medians over --repeats calls after one warm-up call (compile time reported separately).
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import time

os.environ.setdefault("XLA_FLAGS", "--xla_cpu_enable_concurrency_optimized_scheduler=false")

import cv2  # noqa: E402
import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import mujoco  # noqa: E402
import numpy as np  # noqa: E402
from mujoco import mjx  # noqa: E402
from warp_data import warp_data  # noqa: E402  (benchmarks/ is on sys.path when run as a script)

from evals.closed_loop import ClosedLoop, ExpertPolicy, hold_still, plan_episodes  # noqa: E402
from vipra_jax.envs import tasks as T  # noqa: E402
from vipra_jax.envs.bridge_env import BridgeEnv, EnvConfig  # noqa: E402
from vipra_jax.envs.native import NativeEnv  # noqa: E402
from vipra_jax.envs.rollout import expert_rollout  # noqa: E402
from vipra_jax.envs.scene import PhysicsConfig, scene_xml  # noqa: E402
from vipra_jax.envs.warp import WarpEnv  # noqa: E402

# (timestep, solver iterations) pairs for --solver-sweep; the default PhysicsConfig is among them.
SOLVER_SWEEP = ((0.005, 4), (0.005, 2), (0.005, 8), (0.0025, 4), (0.002, 4), (0.01, 4))


def timed(fn, *args, repeats=3):
    t0 = time.perf_counter()
    jax.block_until_ready(fn(*args))
    first = time.perf_counter() - t0
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        jax.block_until_ready(fn(*args))
        times.append(time.perf_counter() - t0)
    med = statistics.median(times)
    return med, max(first - med, 0.0)


def device_name() -> str:
    d = jax.devices()[0]
    if d.platform != "cpu":
        return f"{d.platform}:{getattr(d, 'device_kind', '')}"
    try:
        with open("/proc/cpuinfo") as f:
            model = next(ln.split(":", 1)[1].strip() for ln in f if ln.startswith("model name"))
    except (OSError, StopIteration):
        model = platform.processor()
    return f"cpu:{model} x{os.cpu_count()}"


def bench_physics(n, substeps, objects=None, repeats=3, physics=None, impl="jax"):
    physics = physics or PhysicsConfig()
    m = mujoco.MjModel.from_xml_string(scene_xml(physics, objects))
    mx = mjx.put_model(m, impl=impl)
    env = BridgeEnv(EnvConfig(render=False, physics=physics)) if objects is None else None
    qpos = jnp.asarray(env.home_qpos if env is not None else m.qpos0)

    def fresh():
        if impl == "warp":
            return warp_data(m, n)
        return mjx.make_data(mx)

    @jax.jit
    def run(q):
        def one(q1):
            d = mjx.forward(mx, fresh().replace(qpos=q1))
            d = jax.lax.scan(lambda dd, _: (mjx.step(mx, dd), None), d, None, length=substeps)[0]
            return d.qpos

        return jax.vmap(one)(q)

    q = jnp.broadcast_to(qpos, (n, qpos.shape[0]))
    med, compile_s = timed(run, q, repeats=repeats)
    return {
        "physics_steps_per_s": n * substeps / med,
        "seconds": med,
        "compile_s": compile_s,
        "nv": int(m.nv),
        "npair": int(m.npair),
    }


def native_reset(native: NativeEnv, n: int):
    """Randomised layouts of the four tasks in turn, on native physics."""
    zeros = jnp.zeros(n, jnp.int32)
    keys = jax.random.split(jax.random.PRNGKey(0), n)
    return native.reset_to(keys, jnp.arange(n) % 4, zeros + T.RANDOM, zeros, zeros)


def bench_native_physics(n, threads, repeats=3):
    env = BridgeEnv(EnvConfig(render=False))
    native = NativeEnv(env, n, threads)
    states = native_reset(native, n)
    action = jnp.tile(jnp.array([0.01, 0.0, -0.01, 0.0, 0.0, 0.05, 1.0]), (n, 1))
    command = jax.device_get(native._command(states, action)[1])
    med, _ = timed(lambda: native.physics.step(command), repeats=repeats)
    return {"physics_steps_per_s": n * env.n_substeps / med, "seconds": med, "threads": threads}


def bench_env(n, size, render, repeats=3, shadows=False, backend="mjx"):
    env = (WarpEnv if backend == "warp" else BridgeEnv)(EnvConfig(image_size=size, render=render, shadows=shadows))
    tasks = jnp.arange(n) % 4
    action = jnp.tile(jnp.array([0.01, 0.0, -0.01, 0.0, 0.0, 0.05, 1.0]), (n, 1))
    if backend == "native":
        native = NativeEnv(env, n)
        states = native_reset(native, n)
        step = native.step
    else:
        states = jax.jit(jax.vmap(lambda k, t: env.reset_to(k, t, T.RANDOM, 0)))(
            jax.random.split(jax.random.PRNGKey(0), n), tasks
        )
        step = jax.jit(jax.vmap(env.step))
    med, compile_s = timed(step, states, action, repeats=repeats)
    out = {
        "control_steps_per_s": n / med,
        "physics_steps_per_s": n * env.n_substeps / med,
        "seconds": med,
        "compile_s": compile_s,
    }
    if render:  # the share of the step spent drawing, from the same states
        rend = jax.jit(jax.vmap(lambda s: env.render(s.data, s.info["layout"])[0]))
        r_med, _ = timed(rend, states, repeats=repeats)
        out.update(render_seconds=r_med, render_share=r_med / med)
    return out


def bench_loop(n, size, backend, policy_name, steps=20, repeats=2):
    """Env-steps/s of `ClosedLoop.segment` over `steps` control steps of n grid episodes (tasks in turn)."""
    env = BridgeEnv(EnvConfig(image_size=size))
    policy = ExpertPolicy(env) if policy_name == "expert" else hold_still(14)
    execute = jnp.int32(1 if policy_name == "expert" else 7)
    specs = plan_episodes([t.name for t in T.TASKS], ["grid"], episodes=max(1, -(-n // 4)), repeats=1)
    specs = sorted(specs, key=lambda s: (s.episode, s.task))[:n]
    cl = ClosedLoop(env, policy, steps, record=0, backend=backend)
    i32 = lambda xs: jnp.asarray(np.array(xs, np.int32))  # noqa: E731
    loop = cl.reset(
        jnp.stack([s.key(0) for s in specs]),
        i32([s.task for s in specs]),
        i32([s.variant for s in specs]),
        i32([s.episode for s in specs]),
        {},
    )
    med, compile_s = timed(lambda: cl.segment(policy.weights(), loop, execute), repeats=repeats)
    return {"env_steps_per_s": n * steps / med, "seconds": med, "compile_s": compile_s, "steps": steps}


def bench_eval(n_per_task, size, per_task=False):
    """Wall time of a full evaluation: one model (a table-task batch + a sink batch) or one model per task."""
    if per_task:
        groups = [(T.TASKS[t].name, [t], (T.TASKS[t].name,)) for t in range(len(T.TASKS))]
    else:
        groups = [("table", [0, 1, 2], None), ("sink", [3], None)]
    out = {"scene": "per_task" if per_task else "all_tasks"}
    total_steps, total_s, total_compile = 0, 0.0, 0.0
    for group, tasks, scene in groups:
        env = BridgeEnv(EnvConfig(image_size=size, tasks=scene))
        steps = max(T.TASKS[t].max_steps for t in tasks)
        task = jnp.repeat(jnp.array(tasks), n_per_task)
        episode = jnp.tile(jnp.arange(n_per_task), len(tasks))
        fn = jax.jit(lambda k, t, e, steps=steps, env=env: expert_rollout(env, k, t, e, steps, T.RANDOM))
        med, compile_s = timed(fn, jax.random.PRNGKey(0), task, episode, repeats=1)
        out[f"{group}_seconds"], out[f"{group}_compile_s"] = med, compile_s
        total_steps += len(tasks) * n_per_task * steps
        total_s += med
        total_compile += compile_s
    out.update(
        control_steps=total_steps,
        seconds=total_s,
        compile_s=total_compile,
        seconds_with_compile=total_s + total_compile,
        control_steps_per_s=total_steps / total_s,
    )
    return out


def bench_expert(variant, n, size, montage=None):
    """Expert success over `n` episodes per task of one variant, in one batch holding every task; each episode is
    judged at its own task's final step.

    With `montage` (a path stem), the first two episodes of each task are written as `<stem>.mp4` and a filmstrip
    `<stem>.png`.
    """
    env = BridgeEnv(EnvConfig(image_size=size))
    steps = T.MAX_STEPS
    rows = {}
    task = jnp.repeat(jnp.arange(len(T.TASKS)), n)
    episode = jnp.tile(jnp.arange(n), len(T.TASKS))
    fn = jax.jit(lambda k, t, e, v=T.VARIANTS[variant]: expert_rollout(env, k, t, e, steps, v))
    t0 = time.perf_counter()
    traj = jax.device_get(fn(jax.random.PRNGKey(0), task, episode))
    seconds = time.perf_counter() - t0
    last = np.asarray(T.TASK_MAX_STEPS)[np.asarray(task)] - 1
    b = np.arange(len(task))
    success = traj.success[b, last]
    grasp = np.array([traj.metrics["grasp"][i, : last[i] + 1].max() for i in b])
    if montage:
        from evals.video import filmstrip, write_montage  # noqa: PLC0415

        pick = [t * n + i for t in range(len(T.TASKS)) for i in range(min(2, n))]
        frames = traj.image[pick, :60]
        labels = [f"{T.TASKS[int(task[i])].name} {'ok' if success[i] else 'fail'}" for i in pick]
        write_montage(f"{montage}.mp4", frames, fps=5, cols=4, labels=labels, scale=2)
        cv2.imwrite(f"{montage}.png", filmstrip(frames[::2], num_frames=10, scale=2)[..., ::-1])
    for t, spec in enumerate(T.TASKS):
        sel = np.asarray(task) == t
        rows[spec.name] = {
            "episodes": int(sel.sum()),
            "success": float(success[sel].mean()),
            "grasp": float(grasp[sel].mean()),
        }
    return {"seconds_with_compile": seconds, "rows": rows}


def bench_render(n, size, repeats=3):
    env = BridgeEnv(EnvConfig(image_size=size))
    states = jax.jit(jax.vmap(lambda k, t: env.reset_to(k, t, T.RANDOM, 0)))(
        jax.random.split(jax.random.PRNGKey(0), n), jnp.arange(n) % 4
    )
    rend = jax.jit(jax.vmap(lambda s: env.render(s.data, s.info["layout"])[0]))
    med, compile_s = timed(rend, states, repeats=repeats)
    return {"frames_per_s": n / med, "seconds": med, "compile_s": compile_s}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--backend", nargs="+", default=["mjx"], choices=["mjx", "native", "warp"], help="physics")
    ap.add_argument("--threads", type=int, nargs="+", default=[0], help="native: worker threads (0: every core)")
    ap.add_argument("--physics-worlds", type=int, nargs="*", default=[1, 8], help="physics only, full scene")
    ap.add_argument("--per-task-worlds", type=int, nargs="*", default=[], help="physics only, per-task scenes")
    ap.add_argument(
        "--solver-sweep", type=int, default=0, metavar="N", help="physics at N worlds over timestep x iterations"
    )
    ap.add_argument("--render-worlds", type=int, nargs="*", default=[8], help="the ray caster alone")
    ap.add_argument("--env-worlds", type=int, nargs="*", default=[8], help="BridgeEnv.step with pixels")
    ap.add_argument("--loop-worlds", type=int, nargs="*", default=[], help="the eval closed loop (no-op, expert)")
    ap.add_argument("--sizes", type=int, nargs="+", default=[64])
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--eval", type=int, default=0, metavar="N", help="time an N-episodes-per-task expert evaluation")
    ap.add_argument("--eval-per-task", action="store_true", help="with --eval: also time it with per-task models")
    ap.add_argument("--expert", type=int, default=0, metavar="N", help="expert success: grids + N random episodes")
    ap.add_argument("--montage", default=None, metavar="STEM", help="with --expert: write STEM.mp4 and STEM.png")
    ap.add_argument("--out", default=None)
    args = ap.parse_args()
    dev = device_name()
    substeps = int(round(0.2 / PhysicsConfig().timestep))

    def emit(row):
        row = {"device": dev, "jax": jax.__version__, "load_avg_1min": os.getloadavg()[0], **row}
        if callable(row.get("result")):  # run it, recording a failure (e.g. out of memory) instead of stopping
            fn = row.pop("result")
            try:
                row.update(fn())
            except Exception as e:  # noqa: BLE001
                row["error"] = f"{type(e).__name__}: {str(e)[:300]}"
        line = json.dumps(row)
        print(line, flush=True)
        if args.out:
            with open(args.out, "a") as f:
                f.write(line + "\n")

    for n in args.physics_worlds if "mjx" in args.backend else ():
        emit(
            {"bench": "physics", "scene": "all_tasks", "worlds": n, **bench_physics(n, substeps, repeats=args.repeats)}
        )
    for n in args.physics_worlds if "warp" in args.backend else ():
        emit(
            {
                "bench": "physics",
                "backend": "warp",
                "scene": "all_tasks",
                "worlds": n,
                "result": lambda n=n: bench_physics(n, substeps, repeats=args.repeats, impl="warp"),
            }
        )
    for n in args.physics_worlds if "native" in args.backend else ():
        for threads in args.threads:
            emit(
                {
                    "bench": "physics",
                    "backend": "native",
                    "scene": "all_tasks",
                    "worlds": n,
                    "result": lambda n=n, t=threads: bench_native_physics(n, t, args.repeats),
                }
            )
    for n in args.per_task_worlds:
        for spec in T.TASKS:
            emit(
                {
                    "bench": "physics",
                    "scene": spec.name,
                    "worlds": n,
                    "result": lambda n=n, spec=spec: bench_physics(
                        n, substeps, (spec.source, spec.target), repeats=args.repeats
                    ),
                }
            )
    if args.solver_sweep:
        for timestep, iterations in SOLVER_SWEEP:
            physics = PhysicsConfig(timestep=timestep, iterations=iterations)
            n, k = args.solver_sweep, int(round(0.2 / timestep))
            emit(
                {
                    "bench": "solver",
                    "worlds": n,
                    "timestep": timestep,
                    "iterations": iterations,
                    "result": lambda n=n, k=k, physics=physics: {
                        **(r := bench_physics(n, k, repeats=args.repeats, physics=physics)),
                        "control_steps_per_s": r["physics_steps_per_s"] / k,
                    },
                }
            )
    for n in args.render_worlds:
        for size in args.sizes:
            emit(
                {
                    "bench": "render",
                    "size": size,
                    "worlds": n,
                    "result": lambda n=n, size=size: bench_render(n, size, args.repeats),
                }
            )
    env_backends = args.backend
    for n in args.env_worlds:
        for size in args.sizes:
            for backend in env_backends:
                emit(
                    {
                        "bench": "env",
                        "backend": backend,
                        "size": size,
                        "worlds": n,
                        "result": lambda n=n, size=size, b=backend: bench_env(n, size, True, args.repeats, backend=b),
                    }
                )
    for n in args.loop_worlds:
        for backend in env_backends:
            for policy in ("no-op", "expert"):
                emit(
                    {
                        "bench": "loop",
                        "backend": backend,
                        "policy": policy,
                        "size": args.sizes[0],
                        "worlds": n,
                        "result": lambda n=n, b=backend, p=policy: bench_loop(n, args.sizes[0], b, p),
                    }
                )
    if args.eval:
        for per_task in (False, True) if args.eval_per_task else (False,):
            emit(
                {
                    "bench": "eval",
                    "episodes_per_task": args.eval,
                    "size": args.sizes[0],
                    "result": lambda per_task=per_task: bench_eval(args.eval, args.sizes[0], per_task),
                }
            )
    if args.expert:
        for variant, n in (("grid", T.EPISODES_PER_GRID), ("random", args.expert), ("held_out", args.expert)):
            montage = args.montage if variant == "grid" else None
            emit(
                {
                    "bench": "expert",
                    "variant": variant,
                    "size": args.sizes[0],
                    "result": lambda v=variant, n=n, m=montage: bench_expert(v, n, args.sizes[0], m),
                }
            )


if __name__ == "__main__":
    main()
