"""An episode in memory, and the MCAP layout it is stored in (docs/data_format.md).

One MCAP file holds one episode: per control step a camera frame (Foxglove `CompressedImage`, PNG or JPEG, JSON
encoding), a 7-D action and a proprio state, plus one metadata record with the episode's facts. Actionless
videos (human-proxy embodiments, ingested clips) simply have `actions=None`.
"""

from __future__ import annotations

import typing
from dataclasses import dataclass

import numpy as np
from jaxtyping import Float32, UInt8

SCHEMA_VERSION = 1
METADATA_NAME = "vipra.episode"
ACTION_TOPIC = "/action"
PROPRIO_TOPIC = "/proprio"
IMAGE_SCHEMA_NAME = "foxglove.CompressedImage"
RAW_IMAGE_SCHEMA_NAME = "foxglove.RawImage"  # read too (the Foxglove SDK writes it), never written here
ACTION_SCHEMA_NAME = "vipra.Action"
PROPRIO_SCHEMA_NAME = "vipra.Proprio"
# `CompressedImage.format` values this code writes and reads: png (lossless, the default) and jpeg.
FRAME_FORMATS = ("png", "jpeg")


def image_topic(camera: str) -> str:
    return f"/camera/{camera}"


# Foxglove's published JSON schema for CompressedImage (foxglove/schemas), so Foxglove shows the frames as is.
IMAGE_JSON_SCHEMA = {
    "title": IMAGE_SCHEMA_NAME,
    "description": "A compressed image",
    "type": "object",
    "properties": {
        "timestamp": {
            "type": "object",
            "title": "time",
            "properties": {
                "sec": {"type": "integer", "minimum": 0},
                "nsec": {"type": "integer", "minimum": 0, "maximum": 999999999},
            },
            "description": "Timestamp of image",
        },
        "frame_id": {"type": "string", "description": "Frame of reference for the image"},
        "data": {"type": "string", "contentEncoding": "base64", "description": "Compressed image data"},
        "format": {"type": "string", "description": "Image format\n\nSupported values: `webp`, `jpeg`, `png`"},
    },
}


def _vector_schema(title: str, field: str, doc: str) -> dict:
    return {
        "title": title,
        "type": "object",
        "properties": {
            "step": {"type": "integer", "minimum": 0, "description": "control step index"},
            field: {"type": "array", "items": {"type": "number"}, "description": doc},
        },
    }


ACTION_JSON_SCHEMA = _vector_schema(
    ACTION_SCHEMA_NAME, "action", "end-effector delta: dx dy dz droll dpitch dyaw (m, rad), gripper (+1 open, -1 close)"
)
PROPRIO_JSON_SCHEMA = _vector_schema(PROPRIO_SCHEMA_NAME, "state", "proprioceptive state")


class EpisodeError(ValueError):
    """An episode (file or in-memory) that breaks the schema; the message names the file and topic or field."""


@dataclass(frozen=True)
class EpisodeMeta:
    """Facts about one episode, stored as the MCAP metadata record `vipra.episode`."""

    task: str
    instruction: str
    embodiment: str
    fps: float
    seed: int
    success: bool | None  # None: not known (ingested data that does not say); stored as `null`
    camera: str = "3rd_view"


# each field's type; `NULLABLE_META` fields may also be None
NULLABLE_META = frozenset({"success"})
META_TYPES: dict[str, type] = {
    k: bool if k in NULLABLE_META else t for k, t in typing.get_type_hints(EpisodeMeta).items()
}


@dataclass(frozen=True, eq=False)
class Episode:
    frames: UInt8[np.ndarray, "T H W 3"]
    actions: Float32[np.ndarray, "T A"] | None
    proprio: Float32[np.ndarray, "T P"] | None
    meta: EpisodeMeta

    def __post_init__(self) -> None:
        check_episode(self, where="episode")

    @property
    def num_steps(self) -> int:
        return int(self.frames.shape[0])

    @property
    def image_hw(self) -> tuple[int, int]:
        return int(self.frames.shape[1]), int(self.frames.shape[2])


def check_episode(ep: Episode, where: str) -> None:
    """Refuse arrays of the wrong dtype/shape and non-finite values, naming the field."""
    f = ep.frames
    if not isinstance(f, np.ndarray) or f.dtype != np.uint8 or f.ndim != 4 or f.shape[-1] != 3 or f.shape[0] < 1:
        desc = f"{f.dtype} {f.shape}" if isinstance(f, np.ndarray) else type(f).__name__
        raise EpisodeError(f"{where}: frames: expected uint8 [T, H, W, 3] with T >= 1, got {desc}")
    t = f.shape[0]
    for name, arr in (("actions", ep.actions), ("proprio", ep.proprio)):
        if arr is None:
            continue
        if not isinstance(arr, np.ndarray) or arr.dtype != np.float32 or arr.ndim != 2 or arr.shape[0] != t:
            desc = f"{arr.dtype} {arr.shape}" if isinstance(arr, np.ndarray) else type(arr).__name__
            raise EpisodeError(f"{where}: {name}: expected float32 [{t}, D] (one row per frame), got {desc}")
        bad = np.argwhere(~np.isfinite(arr))
        if bad.size:
            s, d = bad[0]
            raise EpisodeError(f"{where}: {name}: non-finite value {arr[s, d]} at step {s}, dim {d}")
    if not isinstance(ep.meta, EpisodeMeta):
        raise EpisodeError(f"{where}: meta: expected EpisodeMeta, got {type(ep.meta).__name__}")
    for name, tp in META_TYPES.items():
        v = getattr(ep.meta, name)
        if v is None and name in NULLABLE_META:
            continue
        ok = isinstance(v, tp) and not (tp is not bool and isinstance(v, bool))
        if tp is float:
            ok = isinstance(v, int | float) and not isinstance(v, bool)
        if not ok:
            raise EpisodeError(f"{where}: meta.{name}: expected {tp.__name__}, got {v!r}")
    if not ep.meta.fps > 0:
        raise EpisodeError(f"{where}: meta.fps: expected > 0, got {ep.meta.fps}")
    if not ep.meta.camera or "/" in ep.meta.camera:
        raise EpisodeError(f"{where}: meta.camera: expected a non-empty name without '/', got {ep.meta.camera!r}")


def require_same_frame_size(episodes, what: str) -> tuple[int, int]:
    """The common frame size of `episodes`; refuses an empty list or a mix of sizes, naming `what` and the episode."""
    if not episodes:
        raise EpisodeError(f"{what}: no episodes given")
    hw = episodes[0].image_hw
    for i, ep in enumerate(episodes):
        if ep.image_hw != hw:
            raise EpisodeError(f"{what}: episode {i} ({ep.meta.task}): frames are {ep.image_hw}, episode 0 has {hw}")
    return hw


def holdout_split(n: int, every: int) -> tuple[list[int], list[int]]:
    """(train, held-out) episode indices: every `every`-th episode is held out (none when `every` < 1 or n < 2)."""
    held = [i for i in range(n) if every > 0 and n >= 2 and i % every == every - 1]
    return [i for i in range(n) if i not in held], held
