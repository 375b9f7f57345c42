"""A fingerprint of the four tasks' behaviour: the scene's MJCF, the grids, layouts of every variant and the
scripted expert's rollouts on native physics (actions, proprio, per-step metrics, final states) for 4 episodes of
each task and variant, saved as one .npz. Run it on two checkouts and compare, to show a refactor of the task
code changed no behaviour (the task registry's move: every array bit-identical):

    PYTHONPATH=<checkout> python benchmarks/expert_fingerprint.py before.npz   # on each checkout, then
    python -c "import numpy as np, sys; a, b = np.load(sys.argv[1]), np.load(sys.argv[2]); \
        print([k for k in a if not np.array_equal(a[k], b[k])] or 'identical')" before.npz after.npz
"""

import hashlib
import sys

import jax
import jax.numpy as jnp
import numpy as np

from vipra_jax.envs import tasks as T
from vipra_jax.envs.bridge_env import BridgeEnv, EnvConfig
from vipra_jax.envs.native import NativeEnv
from vipra_jax.envs.rollout import native_expert_rollout
from vipra_jax.envs.scene import scene_xml

EPISODES = (0, 7, 13, 22)  # grid ids (the random variants draw from the keys)


def fingerprint() -> dict[str, np.ndarray]:
    out = {}
    env = BridgeEnv(EnvConfig(image_size=32, render=False))
    out["scene_xml"] = np.frombuffer(scene_xml().encode(), np.uint8)
    out["grids"] = T.GRIDS
    n_tasks = len(T.TASKS)
    eps = list(EPISODES)
    task = jnp.repeat(jnp.arange(n_tasks), len(eps)).astype(jnp.int32)
    episode = jnp.tile(jnp.asarray(eps), n_tasks).astype(jnp.int32)
    native = NativeEnv(env, len(task), threads=1)
    for variant in (0, 1, 2):
        # layouts (MJX-free)
        keys = jax.random.split(jax.random.PRNGKey(variant), len(task))
        lay = jax.vmap(lambda k, t, e, v=variant: T.sample_layout(k, t, v, e))(keys, task, episode)
        for f in ("source_pose", "target_pose", "camera_pos", "camera_target", "light_dir", "tint"):
            out[f"v{variant}/layout/{f}"] = np.asarray(getattr(lay, f))
        steps = 120 if variant == 0 else 60
        traj = native_expert_rollout(native, jax.random.PRNGKey(10 + variant), task, episode, steps, variant=variant)
        out[f"v{variant}/action"] = np.asarray(traj.action)
        out[f"v{variant}/proprio"] = np.asarray(traj.proprio)
        for k, v in traj.metrics.items():
            out[f"v{variant}/metrics/{k}"] = np.asarray(v)
        out[f"v{variant}/qpos"] = np.asarray(traj.final.data.qpos)
        out[f"v{variant}/xpos"] = np.asarray(traj.final.data.xpos)
        print(variant, "success", np.asarray(traj.success)[:, -1].reshape(n_tasks, -1).tolist(), flush=True)
    return out


def main() -> None:
    out = fingerprint()
    np.savez(sys.argv[1], **out)
    for k in sorted(out):
        print(k, hashlib.sha256(np.ascontiguousarray(out[k]).tobytes()).hexdigest()[:16])


if __name__ == "__main__":
    main()
