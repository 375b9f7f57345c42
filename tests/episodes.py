"""Synthetic episodes for tests: smooth moving blobs (JPEG-friendly, like rendered scenes) and random actions."""

import numpy as np

from vipra_jax.data import Episode, EpisodeMeta


def blob_frames(num_steps: int, size: int, seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    yy, xx = np.mgrid[:size, :size].astype(np.float32) / size
    centres = rng.uniform(0.2, 0.8, (3, 2))
    velocity = rng.normal(0, 0.004, (3, 2))
    frames = []
    for t in range(num_steps):
        img = np.full((size, size, 3), 40.0, np.float32)
        for c, (cy, cx) in enumerate(np.clip(centres + t * velocity, 0.1, 0.9)):
            img[..., c] += 200 * np.exp(-((yy - cy) ** 2 + (xx - cx) ** 2) / 0.02)
        frames.append(np.clip(img, 0, 255).astype(np.uint8))
    return np.stack(frames)


def make_episode(
    num_steps: int = 100,
    size: int = 64,
    seed: int = 0,
    *,
    actions: bool = True,
    proprio_dim: int = 8,
    task: str = "stack_cube",
) -> Episode:
    rng = np.random.default_rng(seed + 1000)
    act = None
    if actions:
        act = rng.normal(0, 0.01, (num_steps, 7)).astype(np.float32)
        act[:, 6] = np.where(np.arange(num_steps) < num_steps // 2, 1.0, -1.0)
    prop = rng.normal(size=(num_steps, proprio_dim)).astype(np.float32) if proprio_dim else None
    meta = EpisodeMeta(
        task=task,
        instruction="stack the green block on the yellow block",
        embodiment="widowx250s" if actions else "human_proxy",
        fps=5.0,
        seed=seed,
        success=seed % 2 == 0,
    )
    return Episode(frames=blob_frames(num_steps, size, seed), actions=act, proprio=prop, meta=meta)
