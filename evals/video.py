"""Montages of episode batches: an mp4 (OpenCV) with one tile per episode, and a still PNG strip for docs."""

from __future__ import annotations

import math
import os
from collections.abc import Sequence
from pathlib import Path

import cv2
import numpy as np
from jaxtyping import UInt8


def tile(
    frames: UInt8[np.ndarray, "B H W 3"], cols: int | None = None, labels: Sequence[str] | None = None, scale: int = 1
) -> np.ndarray:
    """One RGB image holding B frames in a grid (`cols` per row), each upscaled by `scale`, optionally captioned."""
    b, h, w, _ = frames.shape
    cols = cols or math.ceil(math.sqrt(b))
    rows = math.ceil(b / cols)
    big = np.zeros((rows * h * scale, cols * w * scale, 3), np.uint8)
    for i in range(b):
        img = np.repeat(np.repeat(frames[i], scale, 0), scale, 1)
        if labels is not None:
            img = np.ascontiguousarray(img)
            cv2.putText(
                img,
                labels[i],
                (2, 10 * max(1, scale // 2)),
                cv2.FONT_HERSHEY_SIMPLEX,
                0.3 * max(1, scale / 2),
                (255, 255, 255),
                1,
                cv2.LINE_AA,
            )
        r, c = divmod(i, cols)
        big[r * h * scale : (r + 1) * h * scale, c * w * scale : (c + 1) * w * scale] = img
    return big


def write_montage(
    path: str | os.PathLike[str],
    episodes: UInt8[np.ndarray, "B T H W 3"],
    fps: float = 5.0,
    cols: int | None = None,
    labels: Sequence[str] | None = None,
    scale: int = 2,
) -> Path:
    """Write an mp4 where tile i shows episode i; returns the path."""
    episodes = np.asarray(episodes)
    if episodes.ndim != 5 or episodes.shape[-1] != 3 or episodes.dtype != np.uint8:
        raise ValueError(f"episodes: expected uint8 [B, T, H, W, 3], got {episodes.dtype} {episodes.shape}")
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    first = tile(episodes[:, 0], cols, labels, scale)
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"mp4v"), fps, (first.shape[1], first.shape[0]))
    if not writer.isOpened():
        raise RuntimeError(f"{path}: OpenCV could not open an mp4 writer")
    try:
        for t in range(episodes.shape[1]):
            writer.write(tile(episodes[:, t], cols, labels, scale)[..., ::-1])
    finally:
        writer.release()
    return path


def filmstrip(episodes: UInt8[np.ndarray, "B T H W 3"], num_frames: int = 8, scale: int = 2) -> np.ndarray:
    """An RGB still: one row per episode, `num_frames` evenly spaced frames across."""
    episodes = np.asarray(episodes)
    idx = np.linspace(0, episodes.shape[1] - 1, num_frames).round().astype(int)
    rows = [np.concatenate([np.repeat(np.repeat(f, scale, 0), scale, 1) for f in ep[idx]], 1) for ep in episodes]
    return np.concatenate(rows, 0)
