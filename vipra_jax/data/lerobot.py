"""LeRobot datasets on disk (v2.1 and v3.0), read episode by episode (docs/data_format.md, "Bringing your own data").

v2.1: `meta/info.json`, `meta/episodes.jsonl` ({episode_index, tasks, length}), `meta/tasks.jsonl`, one parquet per
episode (`data_path` template with `episode_chunk`, `episode_index`) and one mp4 per episode and camera
(`video_path` with `video_key`).
v3.0: `meta/info.json`, `meta/episodes/chunk-*/file-*.parquet` (per episode: `length`, `tasks`,
`data/chunk_index`, `data/file_index`, `dataset_from_index`, `dataset_to_index`, `videos/{key}/chunk_index`,
`videos/{key}/file_index`, `videos/{key}/from_timestamp`), `meta/tasks.parquet`, data and video files holding many
episodes each. Image features stored in the parquet (`dtype: image`, PNG/JPEG bytes) are read too.
Nothing is loaded whole: `episodes()` yields one `SourceEpisode` at a time.
"""

from __future__ import annotations

import contextlib
import json
from collections.abc import Callable, Collection, Iterator
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
from jaxtyping import Float32, UInt8

from vipra_jax.data.video_io import IngestError, VideoCursor

VERSIONS = ("v2.1", "v3.0")


@dataclass(frozen=True)
class SourceEpisode:
    """One episode as read from an outside dataset, before resampling and resizing."""

    name: str  # where it came from, for messages and the manifest
    frames: UInt8[np.ndarray, "T H W 3"]
    actions: Float32[np.ndarray, "T A"] | None
    state: Float32[np.ndarray, "T S"] | None
    instruction: str
    fps: float
    camera: str = "3rd_view"  # the episode's camera name (no '/')
    embodiment: str = ""  # what recorded it, where the source says (LeRobot: info.json's robot_type)
    success: bool | None = None  # None: the source does not say
    task: str = ""  # the source's own task name, where it has one (MCAP episodes); else one is made from `name`


def camera_name(key: str) -> str:
    """An episode's camera name from a LeRobot feature key: `observation.images.wrist` -> `wrist`."""
    name = key.rsplit(".", 1)[-1].replace("/", "_").strip()
    return name or "3rd_view"


def _pq():
    import pyarrow.parquet as pq  # noqa: PLC0415 (only the ingesters need pyarrow)

    return pq


def _read_table(path: Path, columns=None):
    try:
        return _pq().read_table(path, columns=columns)
    except FileNotFoundError:
        raise IngestError(f"{path}: parquet file not found") from None
    except Exception as e:  # pyarrow raises ArrowInvalid/OSError subclasses for corrupt files
        raise IngestError(f"{path}: unreadable parquet ({type(e).__name__}: {e})") from None


def _vectors(table, key: str, path: Path) -> np.ndarray:
    if key not in table.column_names:
        raise IngestError(f"{path}: no column {key!r}; columns: {', '.join(table.column_names)}")
    rows = table.column(key).to_pylist()
    try:
        arr = np.asarray(rows, np.float32)
    except ValueError:
        raise IngestError(f"{path}: column {key!r} is not a fixed-length numeric vector per row") from None
    return arr.reshape(len(rows), -1)


def _sorted_records(rows: list, path: Path, layout: str) -> list[dict]:
    """The episodes index in episode order; an empty one, or a row without an integer episode_index, is named."""
    if not rows:
        raise IngestError(f"{path}: lists no episodes (empty); expected {layout}, each with its episode_index")
    for n, r in enumerate(rows):
        idx = r.get("episode_index") if isinstance(r, dict) else None
        if isinstance(idx, bool) or not isinstance(idx, int) or idx < 0:
            raise IngestError(
                f"{path}: entry {n + 1}: expected an object with an integer episode_index >= 0, got {r!r:.80}"
            )
    return sorted(rows, key=lambda r: r["episode_index"])


class LeRobotDataset:
    def __init__(
        self,
        root: str | Path,
        camera: str = "",
        action_key: str = "action",
        state_key: str = "",
        *,
        optional: Collection[str] = (),
        log: Callable[[str], None] = lambda s: None,
    ):
        """`optional`: which of "action" and "state" may be missing from the dataset (then read as absent, and
        said so through `log`) instead of refused; `log` also hears where the task tables disagree."""
        self.root = Path(root)
        self.log = log
        info_path = self.root / "meta" / "info.json"
        if not info_path.is_file():
            raise IngestError(f"{info_path}: not found; expected a LeRobot dataset (meta/info.json)")
        try:
            self.info = json.loads(info_path.read_text())
        except json.JSONDecodeError as e:
            raise IngestError(f"{info_path}: not JSON ({e})") from None
        self.version = str(self.info.get("codebase_version", ""))
        if self.version not in VERSIONS:
            raise IngestError(
                f"{info_path}: codebase_version {self.version!r}; this reader knows {', '.join(VERSIONS)}"
            )
        for field in ("fps", "features", "data_path"):
            if field not in self.info:
                raise IngestError(f"{info_path}: missing field {field!r}")
        self.fps = float(self.info["fps"])
        features = self.info["features"]
        cameras = [k for k, v in features.items() if v.get("dtype") in ("video", "image")]
        if not cameras:
            raise IngestError(f"{info_path}: no video or image feature in 'features'")
        self.camera = camera or cameras[0]
        if self.camera not in cameras:
            raise IngestError(f"{info_path}: camera {self.camera!r} is not a video/image feature; cameras: {cameras}")
        self.camera_dtype = features[self.camera]["dtype"]
        robot = self.info.get("robot_type")
        self.robot_type = robot if isinstance(robot, str) and robot.strip() and "\n" not in robot else ""
        keys = {"action": action_key, "state": state_key}
        for what, key in keys.items():
            if key and key not in features:
                if what not in optional:
                    raise IngestError(f"{info_path}: {what} key {key!r} is not a feature; features: {sorted(features)}")
                log(f"[ingest] {info_path}: no {what} feature {key!r}: the episodes are read without {what}s")
                keys[what] = ""
        self.action_key, self.state_key = keys["action"] or None, keys["state"] or None
        if self.camera_dtype == "video" and "video_path" not in self.info:
            raise IngestError(f"{info_path}: missing field 'video_path' for video feature {self.camera!r}")
        self.tasks = self._tasks()
        self.records = self._episode_records()

    # ------------------------------------------------------------------ metadata
    def _tasks(self) -> dict[int, str]:
        meta = self.root / "meta"
        if self.version == "v2.1":
            path = meta / "tasks.jsonl"
            if not path.is_file():
                return {}
            rows = [json.loads(x) for x in path.read_text().splitlines() if x.strip()]
            return {int(r["task_index"]): str(r["task"]) for r in rows}
        path = meta / "tasks.parquet"
        if not path.is_file():
            return {}
        t = _read_table(path)
        if "task_index" not in t.column_names:
            raise IngestError(f"{path}: no column 'task_index'; columns: {t.column_names}")
        text_cols = [c for c in t.column_names if c != "task_index"]  # "task", or pandas' stored index
        if not text_cols:
            raise IngestError(f"{path}: no task text column besides 'task_index'")
        return {
            int(i): str(s)
            for i, s in zip(t.column("task_index").to_pylist(), t.column(text_cols[0]).to_pylist(), strict=True)
        }

    def _episode_records(self) -> list[dict]:
        meta = self.root / "meta"
        if self.version == "v2.1":
            path = meta / "episodes.jsonl"
            if not path.is_file():
                raise IngestError(f"{path}: not found (v2.1 episodes index)")
            rows = []
            for n, line in enumerate(path.read_text().splitlines()):
                if line.strip():
                    try:
                        rows.append(json.loads(line))
                    except json.JSONDecodeError as e:
                        raise IngestError(f"{path}: line {n + 1} is not JSON ({e})") from None
            return _sorted_records(rows, path, "one JSON object per line")
        files = sorted((meta / "episodes").glob("chunk-*/file-*.parquet"))
        if not files:
            raise IngestError(f"{meta / 'episodes'}: no chunk-*/file-*.parquet (v3.0 episodes index)")
        rows = []
        for f in files:
            rows += _read_table(f).to_pylist()
        return _sorted_records(rows, files[0] if len(files) == 1 else meta / "episodes", "one row per episode")

    def __len__(self) -> int:
        return len(self.records)

    # ------------------------------------------------------------------ episodes
    def _instruction(self, rec: dict, table) -> str:
        """The episode's task as lerobot reads it: the data's `task_index` looked up in the tasks table
        (`tasks.parquet` / `tasks.jsonl`); the episodes index's own `tasks` list only where that cannot be done.
        Where both exist and differ, the tasks table wins and the log says so."""
        listed = rec.get("tasks")
        listed = str(listed[0]) if isinstance(listed, list) and listed else None
        index = None
        if "task_index" in table.column_names and table.num_rows:
            with contextlib.suppress(TypeError, ValueError):
                index = int(table.column("task_index")[0].as_py())
        if index is not None and index in self.tasks:
            task = self.tasks[index]
            if listed is not None and listed != task:
                table_file = "tasks.jsonl" if self.version == "v2.1" else "tasks.parquet"
                self.log(
                    f"[ingest] {self.root}: episode {rec['episode_index']}: meta/{table_file} says {task!r} "
                    f"(task_index {index}), the episodes index says {listed!r}; using meta/{table_file}, as "
                    "lerobot does"
                )
            return task
        return listed or ""

    def _data_path(self, rec: dict) -> Path:
        ep = int(rec["episode_index"])
        chunk = ep // int(self.info.get("chunks_size", 1000))
        if self.version == "v2.1":
            rel = self.info["data_path"].format(episode_chunk=chunk, episode_index=ep)
        else:
            rel = self.info["data_path"].format(
                chunk_index=int(rec["data/chunk_index"]), file_index=int(rec["data/file_index"])
            )
        return self.root / rel

    def _video_path(self, rec: dict) -> Path:
        ep = int(rec["episode_index"])
        if self.version == "v2.1":
            chunk = ep // int(self.info.get("chunks_size", 1000))
            rel = self.info["video_path"].format(episode_chunk=chunk, video_key=self.camera, episode_index=ep)
        else:
            k = f"videos/{self.camera}"
            rel = self.info["video_path"].format(
                video_key=self.camera, chunk_index=int(rec[f"{k}/chunk_index"]), file_index=int(rec[f"{k}/file_index"])
            )
        return self.root / rel

    def _rows(self, rec: dict, path: Path):
        table = _read_table(path)
        if self.version == "v3.0":  # many episodes in one file: this episode's rows
            ep = int(rec["episode_index"])
            mask = np.asarray(table.column("episode_index").to_pylist()) == ep
            table = table.filter(mask)
        if "frame_index" in table.column_names:
            order = np.argsort(np.asarray(table.column("frame_index").to_pylist()), kind="stable")
            table = table.take(order)
        return table

    def episodes(self, cursors: dict | None = None) -> Iterator[SourceEpisode | IngestError]:
        """Each episode in index order; a broken one is yielded as its `IngestError` (the caller skips or stops)."""
        cursors = {} if cursors is None else cursors
        try:
            for rec in self.records:
                try:
                    yield self._episode(rec, cursors)
                except IngestError as e:
                    yield e
        finally:
            for c in cursors.values():
                c.close()

    def _episode(self, rec: dict, cursors: dict) -> SourceEpisode:
        ep = int(rec["episode_index"])
        path = self._data_path(rec)
        table = self._rows(rec, path)
        n = table.num_rows
        if n == 0:
            raise IngestError(f"{path}: no rows for episode {ep}")
        if self.camera_dtype == "image":
            frames = self._images(table, path)
        else:
            video = self._video_path(rec)
            if video not in cursors:
                for c in cursors.values():  # episodes come in order: one open file at a time
                    c.close()
                cursors.clear()
                cursors[video] = VideoCursor(video)
            cur = cursors[video]
            start = 0
            if self.version == "v3.0":
                start = int(round(float(rec[f"videos/{self.camera}/from_timestamp"]) * (cur.fps or self.fps)))
            frames = cur.take(start, n)
        actions = _vectors(table, self.action_key, path) if self.action_key else None
        state = _vectors(table, self.state_key, path) if self.state_key else None
        return SourceEpisode(
            f"{self.root.name}/episode_{ep:06d}",
            frames,
            actions,
            state,
            self._instruction(rec, table),
            self.fps,
            camera=camera_name(self.camera),
            embodiment=self.robot_type,
        )

    def _images(self, table, path: Path) -> np.ndarray:
        if self.camera not in table.column_names:
            raise IngestError(f"{path}: no column {self.camera!r}")
        frames = []
        for i, cell in enumerate(table.column(self.camera).to_pylist()):
            data = cell.get("bytes") if isinstance(cell, dict) else cell
            img = cv2.imdecode(np.frombuffer(data or b"", np.uint8), cv2.IMREAD_COLOR) if data else None
            if img is None:
                raise IngestError(f"{path}: {self.camera} row {i}: image bytes could not be decoded")
            frames.append(img[..., ::-1])
        return np.ascontiguousarray(np.stack(frames))
