"""Small datasets written in the exact on-disk layouts the ingesters read: LeRobot v2.1 and v3.0, SSv2 folders.

Frame i of an episode is a flat grey of value `level(ep, i)` with a white square in one corner, so a test can tell
which source frame survived resampling (the mean survives mp4v compression to a few grey levels) and that the
crop kept the centre. Actions are `action(ep, i)`, exact in parquet.
"""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

CAMERA = "observation.images.cam"
H, W = 48, 64  # not square: the ingester crops the centre


def level(ep: int, i: int) -> int:
    return 20 + 5 * i + 10 * ep


def frame(ep: int, i: int) -> np.ndarray:
    f = np.full((H, W, 3), level(ep, i), np.uint8)
    f[:6, W // 2 - 3 : W // 2 + 3] = 255  # top centre: inside the centre crop
    return f


def action(ep: int, i: int) -> np.ndarray:
    a = np.array([0.01 * i, -0.002 * ep, 0.003, 0.0, 0.0, 0.001 * i, 1.0 if i % 6 < 3 else -1.0], np.float32)
    return a


def write_video(path: Path, frames: list[np.ndarray], fps: float, fourcc: str = "mp4v") -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    w = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*fourcc), fps, (frames[0].shape[1], frames[0].shape[0]))
    assert w.isOpened(), path
    for f in frames:
        w.write(np.ascontiguousarray(f[..., ::-1]))
    w.release()


def _features(fps: float) -> dict:
    return {
        CAMERA: {"dtype": "video", "shape": [H, W, 3], "names": ["height", "width", "channel"]},
        "action": {"dtype": "float32", "shape": [7], "names": None},
        "observation.state": {"dtype": "float32", "shape": [8], "names": None},
        "timestamp": {"dtype": "float32", "shape": [1], "names": None},
        "frame_index": {"dtype": "int64", "shape": [1], "names": None},
        "episode_index": {"dtype": "int64", "shape": [1], "names": None},
        "index": {"dtype": "int64", "shape": [1], "names": None},
        "task_index": {"dtype": "int64", "shape": [1], "names": None},
    }


def _rows(ep: int, n: int, fps: float, task: int, start: int) -> dict:
    return {
        "action": [action(ep, i).tolist() for i in range(n)],
        "observation.state": [[float(ep), float(i)] + [0.0] * 6 for i in range(n)],
        "timestamp": [i / fps for i in range(n)],
        "frame_index": list(range(n)),
        "episode_index": [ep] * n,
        "index": list(range(start, start + n)),
        "task_index": [task] * n,
    }


TASKS = ["put the spoon on the towel", "stack the green block on the yellow block"]


def write_v21(root: Path, lengths=(40, 36), fps: float = 10.0) -> Path:
    meta = root / "meta"
    meta.mkdir(parents=True)
    info = {
        "codebase_version": "v2.1",
        "robot_type": "widowx",
        "fps": fps,
        "total_episodes": len(lengths),
        "total_frames": int(sum(lengths)),
        "chunks_size": 1000,
        "data_path": "data/chunk-{episode_chunk:03d}/episode_{episode_index:06d}.parquet",
        "video_path": "videos/chunk-{episode_chunk:03d}/{video_key}/episode_{episode_index:06d}.mp4",
        "features": _features(fps),
    }
    (meta / "info.json").write_text(json.dumps(info, indent=1))
    (meta / "tasks.jsonl").write_text(
        "".join(json.dumps({"task_index": i, "task": t}) + "\n" for i, t in enumerate(TASKS))
    )
    eps, start = [], 0
    for ep, n in enumerate(lengths):
        eps.append({"episode_index": ep, "tasks": [TASKS[ep % 2]], "length": n})
        path = root / f"data/chunk-000/episode_{ep:06d}.parquet"
        path.parent.mkdir(parents=True, exist_ok=True)
        pq.write_table(pa.table(_rows(ep, n, fps, ep % 2, start)), path)
        write_video(root / f"videos/chunk-000/{CAMERA}/episode_{ep:06d}.mp4", [frame(ep, i) for i in range(n)], fps)
        start += n
    (meta / "episodes.jsonl").write_text("".join(json.dumps(e) + "\n" for e in eps))
    return root


def write_v30(root: Path, lengths=(40, 36, 30), fps: float = 10.0) -> Path:
    """All episodes in one data file and one video file, as LeRobot v3.0 packs them."""
    meta = root / "meta"
    (meta / "episodes/chunk-000").mkdir(parents=True)
    info = {
        "codebase_version": "v3.0",
        "robot_type": "widowx",
        "fps": fps,
        "total_episodes": len(lengths),
        "total_frames": int(sum(lengths)),
        "chunks_size": 1000,
        "data_files_size_in_mb": 100,
        "video_files_size_in_mb": 500,
        "data_path": "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet",
        "video_path": "videos/{video_key}/chunk-{chunk_index:03d}/file-{file_index:03d}.mp4",
        "features": _features(fps),
    }
    (meta / "info.json").write_text(json.dumps(info, indent=1))
    # pandas writes the task strings as the frame's index: a column next to task_index
    pq.write_table(pa.table({"task_index": [0, 1], "__index_level_0__": TASKS}), meta / "tasks.parquet")
    rows: dict[str, list] = {}
    frames, records, start = [], [], 0
    for ep, n in enumerate(lengths):
        for k, v in _rows(ep, n, fps, ep % 2, start).items():
            rows.setdefault(k, []).extend(v)
        frames += [frame(ep, i) for i in range(n)]
        records.append(
            {
                "episode_index": ep,
                "tasks": [TASKS[ep % 2]],
                "length": n,
                "data/chunk_index": 0,
                "data/file_index": 0,
                "dataset_from_index": start,
                "dataset_to_index": start + n,
                f"videos/{CAMERA}/chunk_index": 0,
                f"videos/{CAMERA}/file_index": 0,
                f"videos/{CAMERA}/from_timestamp": start / fps,
                f"videos/{CAMERA}/to_timestamp": (start + n) / fps,
            }
        )
        start += n
    (root / "data/chunk-000").mkdir(parents=True)
    pq.write_table(pa.table(rows), root / "data/chunk-000/file-000.parquet")
    pq.write_table(pa.Table.from_pylist(records), meta / "episodes/chunk-000/file-000.parquet")
    write_video(root / f"videos/{CAMERA}/chunk-000/file-000.mp4", frames, fps)
    return root


LABELS = [
    {"id": "101", "label": "pushing a pen from left to right", "template": "Pushing [something] from left to right"},
    {"id": "7", "label": "lifting a cup", "template": "Lifting [something]"},
]


def write_ssv2(root: Path, lengths=(40, 34), fps: float = 12.0) -> tuple[Path, Path]:
    root.mkdir(parents=True)
    for ep, (row, n) in enumerate(zip(LABELS, lengths, strict=True)):
        write_video(root / f"{row['id']}.webm", [frame(ep, i) for i in range(n)], fps, fourcc="VP80")
    labels = root.parent / f"{root.name}_labels.json"
    labels.write_text(json.dumps(LABELS))
    return root, labels
