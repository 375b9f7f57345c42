"""Two small stages used to test the runner: synthetic videos -> per-episode pixel statistics."""

import json
from pathlib import Path

import numpy as np
from episodes import make_episode

from stages.runner import Payload, Stage
from vipra_jax.data import encode_episode, episode_paths, read_episode

CALLS: list[str] = []


def run_videos(cfg, inputs, seed):
    CALLS.append("toy_videos")
    n = cfg.collect.video_episodes_per_task
    files = {
        f"episodes/episode_{i:06d}.mcap": encode_episode(
            make_episode(num_steps=6, size=cfg.data.image_size, seed=seed * 1000 + i, actions=False, proprio_dim=0)
        )
        for i in range(n)
    }
    return Payload(files=files, metrics={"episodes": n})


def run_stats(cfg, inputs, seed):
    CALLS.append("toy_stats")
    paths = episode_paths(inputs["videos"].path / "episodes")
    means = [float(read_episode(p).frames.mean()) for p in paths]

    def write_table(dest: Path) -> None:  # a writer, as orbax checkpoints will be
        dest.mkdir()
        np.save(dest / "means.npy", np.asarray(means, np.float32))

    return Payload(
        files={"stats.json": json.dumps({"means": means}).encode(), "table": write_table},
        metrics={"mean": float(np.mean(means))},
    )


VIDEOS = Stage("toy_videos", 1, ("data", "collect"), {}, run_videos)
STATS = Stage("toy_stats", 1, ("data",), {"videos": "toy_videos"}, run_stats)
