"""MJX vs native (MuJoCo C) physics: the same layouts and actions, how far apart the trajectories drift.

    python benchmarks/native_consistency.py --save /tmp/mjx.npz                       # MJX, scripted expert
    python benchmarks/native_consistency.py --backend native --actions /tmp/mjx.npz   # C, replaying its actions
    python benchmarks/native_consistency.py --x64 --actions /tmp/mjx.npz              # MJX in float64, replaying
    python benchmarks/native_consistency.py --backend warp --actions /tmp/mjx.npz     # MJX's Warp impl, replaying

Each task's first `--episodes` grid layouts run `--steps` control steps. Without `--actions` the scripted expert
chooses the actions (closed loop); with it, the saved actions are replayed open loop from the same layouts, and the
row gives the deviation from the saved run after each control step: TCP position, source and target object
positions (mm, max over episodes), and whether the grasp metric agrees. `--x64` runs MJX in float64, which splits
the MJX-vs-C gap into its float32 part and the rest (colliders, solver).

`--backend warp` runs the env on MuJoCo Warp (`physics.backend warp`: `vipra_jax/envs/warp.py`, MJX's Warp
implementation through XLA's FFI; needs `warp-lang`, on CPU or a CUDA GPU) in the same jitted scan as MJX, closed
loop or replaying; its grasp metric is the contact test of the native backend (both pads within 0.5 mm).
"""

from __future__ import annotations

import argparse
import os
import sys

os.environ.setdefault("XLA_FLAGS", "--xla_cpu_enable_concurrency_optimized_scheduler=false")
if "--x64" in sys.argv:
    os.environ["JAX_ENABLE_X64"] = "1"

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402
from rows import emit  # noqa: E402  (benchmarks/ is on sys.path when run as a script)

from vipra_jax.envs import expert as X  # noqa: E402
from vipra_jax.envs import tasks as T  # noqa: E402
from vipra_jax.envs.bridge_env import BridgeEnv, EnvConfig  # noqa: E402
from vipra_jax.envs.native import NativeEnv  # noqa: E402
from vipra_jax.envs.warp import WarpEnv  # noqa: E402


def observe(env: BridgeEnv, s) -> dict:
    """What is compared, for a batch of states."""
    task = s.info["layout"].task
    body = jnp.asarray(env.object_body)
    src, tgt = body[jnp.asarray(T.SOURCE)[task]], body[jnp.asarray(T.TARGET)[task]]
    b = jnp.arange(task.shape[0])
    return {
        "tcp": s.data.site_xpos[:, env.tcp_site],
        "source": s.data.xpos[b, src],
        "target": s.data.xpos[b, tgt],
        "grasp": s.metrics["grasp"],
        "success": s.metrics["success"],
    }


def run(env: BridgeEnv, backend: str, keys, task, episode, steps: int, actions=None) -> dict:
    """Per-step observations [T + 1, B, ...] (index 0: after reset) and the actions [T, B, 7]."""
    b = task.shape[0]
    zeros = jnp.zeros(b, jnp.int32)
    experts = jax.vmap(lambda k: X.init(k, 1.0))(jax.random.split(jax.random.PRNGKey(1), b))
    act = jax.vmap(lambda s, e: X.act(s, e, env.object_body, env.tcp_site))
    look = jax.jit(lambda s: observe(env, s))
    if backend == "warp":  # the MJX path below, on MuJoCo Warp's kernels
        env = WarpEnv(env.cfg)
    if backend == "native":
        native = NativeEnv(env, b, threads=0)
        s = native.reset_to(keys, task, zeros + T.GRID, episode, zeros)
        choose = jax.jit(act)
        records, taken = [look(s)], []
        for t in range(steps):
            a, experts = (jnp.asarray(actions[t]), experts) if actions is not None else choose(s, experts)
            s = native.step(s, a)
            records.append(look(s))
            taken.append(a)
        out = jax.tree.map(lambda *xs: np.stack(xs), *jax.device_get(records))
        return out | {"action": np.stack(jax.device_get(taken))}

    @jax.jit
    def mjx_run(keys, experts, actions):
        s = jax.vmap(lambda k, t, e: env.reset_to(k, t, T.GRID, e))(keys, task, episode)

        def one(c, a):
            s, e = c
            if actions is None:
                a, e = act(s, e)
            # under --x64 some leaves come out float64 where reset made them float32: keep reset's dtypes
            s = jax.tree.map(lambda new, old: new.astype(old.dtype), jax.vmap(env.step)(s, a), s)
            return (s, e), (observe(env, s), a)

        first = observe(env, s)
        _, (obs, taken) = jax.lax.scan(one, (s, experts), actions, length=steps)
        return jax.tree.map(lambda a, b: jnp.concatenate([a[None], b]), first, obs), taken

    xs = None if actions is None else jnp.asarray(actions, jnp.float32)  # targets stay float32 under --x64
    obs, taken = jax.device_get(mjx_run(keys, experts, xs))
    return obs | {"action": taken}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--backend", default="mjx", choices=["mjx", "native", "warp"])
    ap.add_argument("--x64", action="store_true", help="MJX in float64 (JAX_ENABLE_X64)")
    ap.add_argument("--episodes", type=int, default=6, help="grid layouts per task (ids 0, 4, 8, ...)")
    ap.add_argument("--steps", type=int, default=10)
    ap.add_argument("--actions", default=None, help="replay this saved run's actions and compare with it")
    ap.add_argument("--save", default=None, help="write this run (observations, actions) to an .npz")
    ap.add_argument("--out", default=None)
    args = ap.parse_args()
    env = BridgeEnv(EnvConfig(render=False))
    ids = [(4 * i) % T.EPISODES_PER_GRID for i in range(args.episodes)]
    task = jnp.repeat(jnp.arange(len(T.TASKS)), len(ids))
    episode = jnp.tile(jnp.asarray(ids), len(T.TASKS))
    keys = jax.random.split(jax.random.PRNGKey(0), task.shape[0])
    ref = dict(np.load(args.actions)) if args.actions else None
    actions = ref["action"][: args.steps] if ref else None
    out = run(env, args.backend, keys, task, episode, args.steps, actions)
    if args.save:
        np.savez(args.save, **out)
    label = f"{args.backend}{'-f64' if args.x64 else ''}"
    if ref is None:
        emit({"bench": "consistency", "run": label, "grasp_at_end": float(out["grasp"][-1].mean())}, args.out)
        return
    for t in range(args.steps + 1):
        row = {"bench": "consistency", "run": f"{label} replaying {os.path.basename(args.actions)}", "step": t}
        for k in ("tcp", "source", "target"):
            d = 1000 * np.linalg.norm(out[k][t] - ref[k][t], axis=-1)  # [B] mm
            row[f"{k}_mm_max"] = float(d.max())
            row[f"{k}_mm_by_task"] = [float(d[np.asarray(task) == i].max()) for i in range(len(T.TASKS))]
        row["grasp_agree"] = float((out["grasp"][t] == ref["grasp"][t]).mean())
        emit(row, args.out)


if __name__ == "__main__":
    main()
