"""Film the scripted expert on each Bridge task: an mp4 montage and a PNG filmstrip (used for docs/).

python -m evals.expert_montage --size 128 --episodes 2 --out docs/bridge_tasks
"""

from __future__ import annotations

import argparse
import os

os.environ.setdefault("XLA_FLAGS", "--xla_cpu_enable_concurrency_optimized_scheduler=false")

import cv2  # noqa: E402
import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

from evals.video import filmstrip, write_montage  # noqa: E402
from vipra_jax.envs import tasks as T  # noqa: E402
from vipra_jax.envs.bridge_env import BridgeEnv, EnvConfig  # noqa: E402
from vipra_jax.envs.rollout import expert_rollout  # noqa: E402


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--size", type=int, default=128)
    ap.add_argument("--episodes", type=int, default=1, help="grid episodes per task")
    ap.add_argument("--steps", type=int, default=60)
    ap.add_argument("--variant", choices=sorted(T.VARIANTS), default="grid")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out", default="docs/bridge_tasks", help="path stem: writes STEM.mp4 and STEM.png")
    args = ap.parse_args()
    env = BridgeEnv(EnvConfig(image_size=args.size))
    n = args.episodes
    task = jnp.repeat(jnp.arange(len(T.TASKS)), n)
    episode = jnp.tile(jnp.arange(n) * (T.EPISODES_PER_GRID // max(n, 1)), len(T.TASKS))
    fn = jax.jit(lambda k: expert_rollout(env, k, task, episode, args.steps, T.VARIANTS[args.variant]))
    traj = jax.device_get(fn(jax.random.PRNGKey(args.seed)))
    success = traj.success[:, -1]
    labels = [f"{T.TASKS[int(t)].name}: {'success' if s else 'fail'}" for t, s in zip(task, success, strict=True)]
    os.makedirs(os.path.dirname(args.out) or ".", exist_ok=True)
    write_montage(f"{args.out}.mp4", traj.image, fps=5, cols=len(T.TASKS), labels=labels, scale=1)
    cv2.imwrite(f"{args.out}.png", filmstrip(traj.image, num_frames=8, scale=1)[..., ::-1])
    print(f"{args.out}.mp4, {args.out}.png: " + ", ".join(labels))
    print("success per episode:", np.asarray(success).tolist())


if __name__ == "__main__":
    main()
