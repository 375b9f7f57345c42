"""Montages of episode batches: an H.264 mp4 with one tile per episode, and a still PNG strip for docs.

The mp4 is H.264 (libx264 through PyAV's FFmpeg) in yuv420p with the index up front (`faststart`): what browsers,
the report page (evals/report_html.py) and most previews play. One encoder thread, so two builds of the same frames
give the same bytes (the montage is an eval payload file, hashed in its manifest and compared by `make repro`).
"""

from __future__ import annotations

import math
import os
from collections.abc import Sequence
from fractions import Fraction
from pathlib import Path

import cv2
import numpy as np
from jaxtyping import UInt8

# x264's constant-quality factor: 17 is near transparent for these flat, rendered frames (tests/test_video.py
# decodes a montage back within a few grey levels) and keeps a 16-episode 64 px montage near 100 kB.
CRF = 17


def _pyav():
    """PyAV, imported where a video is written or read: an evaluation with `eval.montage_episodes 0` needs none (the
    offline GPU machine's carried tree has no room for its 30 MB wheel beside the others, docs/gpu.md)."""
    try:
        import av  # noqa: PLC0415
    except ImportError:
        raise RuntimeError(
            "montage.mp4: PyAV is not installed (pip install 'av>=18.1.1'); or evaluate with --eval.montage_episodes 0"
        ) from None
    return av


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
    """Write an H.264 mp4 where tile i shows episode i; returns the path. A grid of odd height or width gets one
    black row or column (yuv420p needs even sizes)."""
    episodes = np.asarray(episodes)
    if episodes.ndim != 5 or episodes.shape[-1] != 3 or episodes.dtype != np.uint8:
        raise ValueError(f"episodes: expected uint8 [B, T, H, W, 3], got {episodes.dtype} {episodes.shape}")
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    frames = [tile(episodes[:, t], cols, labels, scale) for t in range(episodes.shape[1])]
    h, w = frames[0].shape[:2]
    pad = ((0, h % 2), (0, w % 2), (0, 0))
    av = _pyav()
    with av.open(str(path), "w", format="mp4", options={"movflags": "+faststart"}) as out:
        stream = out.add_stream("libx264", rate=Fraction(fps).limit_denominator(1000))
        stream.width, stream.height = w + w % 2, h + h % 2
        stream.pix_fmt = "yuv420p"
        stream.options = {"crf": str(CRF), "preset": "medium", "threads": "1"}
        stream.codec_context.thread_count = 1
        for img in frames:
            out.mux(stream.encode(av.VideoFrame.from_ndarray(np.pad(img, pad), format="rgb24")))
        out.mux(stream.encode())  # flush the encoder's delayed frames
    return path


def read_video(path: str | os.PathLike[str]) -> tuple[UInt8[np.ndarray, "T H W 3"], str, float]:
    """Every frame of a video file as RGB, its codec's name and its duration in seconds (for tests and checks)."""
    with _pyav().open(str(path)) as f:
        stream = f.streams.video[0]
        frames = np.stack([fr.to_ndarray(format="rgb24") for fr in f.decode(stream)])
        seconds = float(stream.duration * stream.time_base) if stream.duration else len(frames) / float(stream.rate)
        return frames, stream.codec_context.name, seconds


def filmstrip(episodes: UInt8[np.ndarray, "B T H W 3"], num_frames: int = 8, scale: int = 2) -> np.ndarray:
    """An RGB still: one row per episode, `num_frames` evenly spaced frames across."""
    episodes = np.asarray(episodes)
    idx = np.linspace(0, episodes.shape[1] - 1, num_frames).round().astype(int)
    rows = [np.concatenate([np.repeat(np.repeat(f, scale, 0), scale, 1) for f in ep[idx]], 1) for ep in episodes]
    return np.concatenate(rows, 0)
