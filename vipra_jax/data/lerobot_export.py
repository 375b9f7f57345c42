"""A `videos` or `demos` artifact -> a LeRobot dataset (v3.0 or v2.1) that LeRobot's loaders and our ingester read.

The layout is LeRobot's own (docs/data_format.md, "Taking episodes to LeRobot"):

- `meta/info.json`: `codebase_version`, `robot_type` (the episodes' embodiment), `fps`, totals, `chunks_size`,
  the `data_path` / `video_path` templates and `features` (the camera as a `video` feature
  `observation.images.<camera>`, `action` [A] and `observation.state` [P] where the episodes have them, and the
  index columns `timestamp`, `frame_index`, `episode_index`, `index`, `task_index`);
- one parquet row per frame with those columns;
- the frames as mp4 (MPEG-4 part 2 through OpenCV, which every FFmpeg decodes; LeRobot's own datasets use AV1 or
  H.264, which OpenCV wheels cannot encode), one file per episode (v2.1) or all episodes in one file (v3.0), as
  each version lays them out;
- tasks (`tasks.jsonl` / `tasks.parquet`: the instructions), episodes (`episodes.jsonl` / `episodes/chunk-000/
  file-000.parquet` with the data and video offsets of each episode) and stats (`episodes_stats.jsonl` per episode
  for v2.1, `stats.json` for v3.0: min, max, mean, std, count per feature; images per channel in [0, 1]).

Nothing is overwritten: the output directory must not exist or be empty, and is written under a temporary name
(`.OUT.<8 hex>.tmp` beside it, holding a record of the writing process until the rename) and renamed when complete.
The temporary directory of an export that was killed is removed by the next export to the same OUT, once its
record says its process is gone (same host, no such pid); a live one, or one without a record, is left alone.
"""

from __future__ import annotations

import glob
import json
import os
import platform
import re
import shutil
import uuid
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from vipra_jax.artifacts import DISK_ERRNOS, Artifact, disk_error_message
from vipra_jax.data.episode import Episode
from vipra_jax.data.mcap_io import episode_paths, iter_episodes
from vipra_jax.data.video_io import IngestError

VERSIONS = ("v3.0", "v2.1")
OWNER = ".vipra-export-owner"  # inside the temporary directory: "<pid> <host>" of the process writing it
CHUNKS_SIZE = 1000
V21_DATA = "data/chunk-{episode_chunk:03d}/episode_{episode_index:06d}.parquet"
V21_VIDEO = "videos/chunk-{episode_chunk:03d}/{video_key}/episode_{episode_index:06d}.mp4"
V30_DATA = "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet"
V30_VIDEO = "videos/{video_key}/chunk-{chunk_index:03d}/file-{file_index:03d}.mp4"


def _stats(x: np.ndarray, axes: tuple[int, ...]) -> dict[str, Any]:
    x = x.astype(np.float64)
    return {
        "min": x.min(axes).tolist(),
        "max": x.max(axes).tolist(),
        "mean": x.mean(axes).tolist(),
        "std": x.std(axes).tolist(),
        "count": [int(np.prod([x.shape[a] for a in axes]))],
    }


class _ImageStats:
    """Per-channel min, max, mean, std of frames in [0, 1] over everything added, shaped [3, 1, 1] as LeRobot
    stores image stats; `count` is the number of frames."""

    def __init__(self) -> None:
        self.n, self.frames = 0, 0
        self.sum, self.sq = np.zeros(3), np.zeros(3)
        self.lo, self.hi = np.full(3, np.inf), np.full(3, -np.inf)

    def add(self, frames: np.ndarray) -> _ImageStats:
        x = frames.reshape(-1, 3).astype(np.float64) / 255.0
        self.n += len(x)
        self.frames += len(frames)
        self.sum += x.sum(0)
        self.sq += (x * x).sum(0)
        self.lo, self.hi = np.minimum(self.lo, x.min(0)), np.maximum(self.hi, x.max(0))
        return self

    def value(self) -> dict[str, Any]:
        mean = self.sum / self.n
        std = np.sqrt(np.maximum(self.sq / self.n - mean * mean, 0.0))
        per = {"min": self.lo, "max": self.hi, "mean": mean, "std": std}
        return {**{k: [[[float(c)]] for c in v] for k, v in per.items()}, "count": [self.frames]}


def _tasks_table(pa, tasks: dict[str, int]):
    """`tasks.parquet` as pandas writes LeRobot's: the task strings are the frame's index, stored as the column
    `__index_level_0__` with pandas' schema metadata (pandas reads them back as the index)."""
    table = pa.table({"task_index": list(tasks.values()), "__index_level_0__": list(tasks)})
    pandas_meta = {
        "index_columns": ["__index_level_0__"],
        "column_indexes": [],
        "columns": [
            {"name": "task_index", "field_name": "task_index", "pandas_type": "int64", "numpy_type": "int64"},
            {"name": None, "field_name": "__index_level_0__", "pandas_type": "unicode", "numpy_type": "object"},
        ],
        "creator": {"library": "pyarrow", "version": pa.__version__},
        "pandas_version": "2.2.3",
    }
    return table.replace_schema_metadata({"pandas": json.dumps(pandas_meta)})


class _Video:
    def __init__(self, path: Path, fps: float, hw: tuple[int, int]):
        path.parent.mkdir(parents=True, exist_ok=True)
        self.path = path
        self.w = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"mp4v"), fps, (hw[1], hw[0]))
        if not self.w.isOpened():
            raise IngestError(f"{path}: OpenCV cannot write an mp4v video here")

    def add(self, frames: np.ndarray) -> None:
        for f in frames:
            self.w.write(np.ascontiguousarray(f[..., ::-1]))

    def close(self) -> None:
        self.w.release()


def _columns(ep: Episode, e: int, start: int, task: int, fps: float) -> dict[str, list]:
    n = ep.num_steps
    cols: dict[str, list] = {}
    if ep.actions is not None:
        cols["action"] = ep.actions.tolist()
    if ep.proprio is not None:
        cols["observation.state"] = ep.proprio.tolist()
    cols.update(
        timestamp=[float(np.float32(i / fps)) for i in range(n)],
        frame_index=list(range(n)),
        episode_index=[e] * n,
        index=list(range(start, start + n)),
        task_index=[task] * n,
    )
    return cols


def export_lerobot(
    art: Artifact, out: str | os.PathLike[str], version: str = "v3.0", log: Callable[[str], None] = print
) -> Path:
    """Write the episodes of `art` (a `videos` or `demos` artifact) as a LeRobot `version` dataset at `out`."""
    import pyarrow as pa  # noqa: PLC0415 (only export and ingest need pyarrow)
    import pyarrow.parquet as pq  # noqa: PLC0415

    if version not in VERSIONS:
        raise IngestError(f"--version: expected one of {', '.join(VERSIONS)}, got {version!r}")
    if art.stage not in ("videos", "demos"):
        raise IngestError(f"{art.stage}/{art.id}: not a videos or demos artifact")
    out = Path(out)
    if out.exists() and (not out.is_dir() or any(out.iterdir())):
        raise IngestError(f"{out}: exists and is not an empty directory; refusing to write into it")
    paths = episode_paths(art.path / "episodes")
    if not paths:
        raise IngestError(f"{art.stage}/{art.id}: no episodes")
    _remove_dead_exports(out, log)
    tmp = out.with_name(f".{out.name}.{uuid.uuid4().hex[:8]}.tmp")
    try:
        tmp.mkdir(parents=True)
        (tmp / OWNER).write_text(f"{os.getpid()} {platform.node()}\n")
        _write(paths, tmp, version, art, pa, pq)
        (tmp / OWNER).unlink()
        if out.exists():
            out.rmdir()
        os.replace(tmp, out)
    except BaseException as e:
        shutil.rmtree(tmp, ignore_errors=True)
        if isinstance(e, OSError) and e.errno in DISK_ERRNOS:  # disk full, read-only: one line, nothing left
            raise IngestError(disk_error_message(e, f"exporting to {out}")) from e
        raise
    log(f"[export] {art.stage}/{art.id}: {len(paths)} episodes -> LeRobot {version} at {out}")
    return out


def _pid_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:  # alive, someone else's
        return True
    return True


def _remove_dead_exports(out: Path, log: Callable[[str], None]) -> None:
    """Remove the temporary directories of killed exports to `out`: named as this module names them, with an owner
    record of this host whose process no longer exists. Anything else beside `out` is not touched."""
    pattern = re.compile(rf"\.{re.escape(out.name)}\.[0-9a-f]{{8}}\.tmp")
    for sib in sorted(out.parent.glob(f".{glob.escape(out.name)}.*.tmp")) if out.parent.is_dir() else []:
        if not (pattern.fullmatch(sib.name) and sib.is_dir() and not sib.is_symlink()):
            continue
        try:
            pid_text, host = (sib / OWNER).read_text().split()
            pid = int(pid_text)
        except (OSError, ValueError):
            continue  # no record (or not ours): left alone
        if host == platform.node() and pid != os.getpid() and not _pid_alive(pid):
            shutil.rmtree(sib, ignore_errors=True)
            log(f"[export] removed {sib}: the leftover of an export that was killed (process {pid} is gone)")


def _write(paths: Sequence[Path], root: Path, version: str, art: Artifact, pa, pq) -> None:
    meta_dir = root / "meta"
    meta_dir.mkdir()
    tasks: dict[str, int] = {}
    records: list[dict] = []
    ep_stats: list[dict] = []
    all_cols: dict[str, list] = {}
    first: Episode | None = None
    images = _ImageStats()
    video = None
    key = ""
    start = 0
    for e, ep in enumerate(iter_episodes(paths)):
        if first is None:
            first, key = ep, f"observation.images.{ep.meta.camera}"
            fps, hw = float(ep.meta.fps), ep.image_hw
            if version == "v3.0":
                video = _Video(root / V30_VIDEO.format(video_key=key, chunk_index=0, file_index=0), fps, hw)
        where = f"{art.stage}/{art.id} episode {e}"
        if ep.image_hw != hw or ep.meta.fps != fps or f"observation.images.{ep.meta.camera}" != key:
            raise IngestError(f"{where}: another frame size, rate or camera than episode 0 (one dataset has one)")
        if (ep.actions is None) != (first.actions is None) or (ep.proprio is None) != (first.proprio is None):
            raise IngestError(f"{where}: has actions/proprio where episode 0 has not (or the other way round)")
        text = ep.meta.instruction or ep.meta.task
        task = tasks.setdefault(text, len(tasks))
        cols = _columns(ep, e, start, task, fps)
        stats = {k: _stats(np.asarray(v, np.float64).reshape(ep.num_steps, -1), (0,)) for k, v in cols.items()}
        stats[key] = _ImageStats().add(ep.frames).value()
        images.add(ep.frames)
        rec: dict[str, Any] = {"episode_index": e, "tasks": [text], "length": ep.num_steps}
        if version == "v2.1":
            chunk = e // CHUNKS_SIZE
            data = root / V21_DATA.format(episode_chunk=chunk, episode_index=e)
            data.parent.mkdir(parents=True, exist_ok=True)
            pq.write_table(pa.table(cols), data)
            v = _Video(root / V21_VIDEO.format(episode_chunk=chunk, video_key=key, episode_index=e), fps, hw)
            v.add(ep.frames)
            v.close()
            ep_stats.append({"episode_index": e, "stats": stats})
        else:
            for k, col in cols.items():
                all_cols.setdefault(k, []).extend(col)
            video.add(ep.frames)
            rec.update(
                {
                    "data/chunk_index": 0,
                    "data/file_index": 0,
                    "dataset_from_index": start,
                    "dataset_to_index": start + ep.num_steps,
                    f"videos/{key}/chunk_index": 0,
                    f"videos/{key}/file_index": 0,
                    f"videos/{key}/from_timestamp": start / fps,
                    f"videos/{key}/to_timestamp": (start + ep.num_steps) / fps,
                }
            )
        records.append(rec)
        start += ep.num_steps
    assert first is not None
    h, w = hw
    features: dict[str, Any] = {
        key: {
            "dtype": "video",
            "shape": [h, w, 3],
            "names": ["height", "width", "channel"],
            "info": {"video.fps": fps, "video.codec": "mpeg4", "video.pix_fmt": "yuv420p", "has_audio": False},
        }
    }
    if first.actions is not None:
        names = ["dx", "dy", "dz", "droll", "dpitch", "dyaw", "gripper"]
        a = first.actions.shape[1]
        features["action"] = {"dtype": "float32", "shape": [a], "names": names if a == 7 else None}
    if first.proprio is not None:
        features["observation.state"] = {"dtype": "float32", "shape": [first.proprio.shape[1]], "names": None}
    for k, dt in (("timestamp", "float32"), ("frame_index", "int64"), ("episode_index", "int64")):
        features[k] = {"dtype": dt, "shape": [1], "names": None}
    features["index"] = {"dtype": "int64", "shape": [1], "names": None}
    features["task_index"] = {"dtype": "int64", "shape": [1], "names": None}
    info = {
        "codebase_version": version,
        "robot_type": first.meta.embodiment,
        "fps": fps,
        "total_episodes": len(records),
        "total_frames": start,
        "total_tasks": len(tasks),
        "chunks_size": CHUNKS_SIZE,
        "data_path": V21_DATA if version == "v2.1" else V30_DATA,
        "video_path": V21_VIDEO if version == "v2.1" else V30_VIDEO,
        "features": features,
    }
    # where it came from, beside info.json rather than in it: lerobot's DatasetInfo warns about fields it lacks
    provenance = {"source": f"vipra-jax {art.stage}/{art.id}", "payload_digest": art.manifest.get("payload_digest")}
    (meta_dir / "vipra_source.json").write_text(json.dumps(provenance, indent=1))
    if version == "v2.1":
        info.update(
            total_chunks=(len(records) - 1) // CHUNKS_SIZE + 1,
            total_videos=len(records),
            splits={"train": f"0:{len(records)}"},
        )
        (meta_dir / "tasks.jsonl").write_text(
            "".join(json.dumps({"task_index": i, "task": t}) + "\n" for t, i in tasks.items())
        )
        (meta_dir / "episodes.jsonl").write_text("".join(json.dumps(r) + "\n" for r in records))
        (meta_dir / "episodes_stats.jsonl").write_text("".join(json.dumps(s) + "\n" for s in ep_stats))
    else:
        video.close()
        info.update(data_files_size_in_mb=100, video_files_size_in_mb=500, splits={"train": f"0:{len(records)}"})
        data = root / V30_DATA.format(chunk_index=0, file_index=0)
        data.parent.mkdir(parents=True)
        pq.write_table(pa.table(all_cols), data)
        (meta_dir / "episodes/chunk-000").mkdir(parents=True)
        pq.write_table(pa.Table.from_pylist(records), meta_dir / "episodes/chunk-000/file-000.parquet")
        pq.write_table(_tasks_table(pa, tasks), meta_dir / "tasks.parquet")
        stats = {k: _stats(np.asarray(v, np.float64).reshape(start, -1), (0,)) for k, v in all_cols.items()}
        stats[key] = images.value()
        (meta_dir / "stats.json").write_text(json.dumps(stats, indent=1))
    (meta_dir / "info.json").write_text(json.dumps(info, indent=1))
