"""brax PPO on one Bridge task's dense reach-and-grasp reward: the learning curve as JSONL rows (GPU).

    python benchmarks/ppo_reach.py [--task stack_cube] [--timesteps 5000000] [--num-envs 2048] [--out rows.jsonl]

`vipra_jax.train.ppo`: `BridgeEnv(reward="reach_grasp", state_obs=True, render=False)`, state observations (TCP,
gripper, both objects), actions in [-1, 1] scaled to the control limits with roll and pitch frozen, driven by
`brax.training.agents.ppo.train` through `wrap_for_brax_training` (a new layout every episode unless
--replay-layouts). One row per evaluation (the first before any training): env steps, the evaluator's mean episode
reward and its std over --eval-envs episodes, the fraction of episode steps with a grasp and with success, wall
time, and training env steps/s. A last row holds the config and the device. On a 2-core CPU the physics compiles for
minutes: run it on a GPU.
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import time

os.environ.setdefault("XLA_FLAGS", "--xla_cpu_enable_concurrency_optimized_scheduler=false")

import jax  # noqa: E402
from rows import emit  # noqa: E402  (benchmarks/ is on sys.path when run as a script)

from vipra_jax.train import ppo  # noqa: E402


def main() -> None:
    d = ppo.PPOConfig()
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--task", default=d.task)
    ap.add_argument("--timesteps", type=int, default=d.num_timesteps)
    ap.add_argument("--num-envs", type=int, default=d.num_envs)
    ap.add_argument("--episode-length", type=int, default=d.episode_length)
    ap.add_argument("--batch-size", type=int, default=d.batch_size)
    ap.add_argument("--num-minibatches", type=int, default=d.num_minibatches)
    ap.add_argument("--evals", type=int, default=d.num_evals)
    ap.add_argument("--eval-envs", type=int, default=d.num_eval_envs)
    ap.add_argument("--lr", type=float, default=d.learning_rate)
    ap.add_argument("--seed", type=int, default=d.seed)
    ap.add_argument("--replay-layouts", action="store_true", help="each world replays its first layout")
    ap.add_argument("--out", default=None)
    args = ap.parse_args()
    cfg = dataclasses.replace(
        d,
        task=args.task,
        num_timesteps=args.timesteps,
        num_envs=args.num_envs,
        episode_length=args.episode_length,
        batch_size=args.batch_size,
        num_minibatches=args.num_minibatches,
        num_evals=args.evals,
        num_eval_envs=args.eval_envs,
        learning_rate=args.lr,
        full_reset=not args.replay_layouts,
        seed=args.seed,
    )
    start = time.time()
    length = cfg.episode_length

    def progress(step: int, metrics: dict) -> None:
        row = {
            "bench": "ppo_reach",
            "task": cfg.task,
            "env_steps": int(step),
            "episode_reward": float(metrics["eval/episode_reward"]),
            "episode_reward_std": float(metrics["eval/episode_reward_std"]),
            "grasp_frac": float(metrics["eval/episode_grasp"]) / length,
            "success_frac": float(metrics["eval/episode_success"]) / length,
            "wall_s": round(time.time() - start, 1),
        }
        if "training/sps" in metrics:
            row["train_steps_per_s"] = round(float(metrics["training/sps"]), 1)
        emit(row, args.out)

    ppo.train(cfg, progress)
    device = jax.devices()[0]
    config = {k: list(v) if isinstance(v, tuple) else v for k, v in dataclasses.asdict(cfg).items()}
    final = {"bench": "ppo_reach", "final": True, "wall_s": round(time.time() - start, 1)}
    emit({**final, "device": device.device_kind, "config": config}, args.out)


if __name__ == "__main__":
    main()
