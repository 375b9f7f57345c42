"""Video files in (OpenCV), frames out: sequential decoding, time windows, square resizing, rate resampling.

Decoding errors name the file: a container OpenCV cannot open, or a stream it opens but cannot decode (an AV1 file
on a build without an AV1 decoder reads zero frames), is an `IngestError`, never an empty episode.
"""

from __future__ import annotations

import os
from pathlib import Path

import cv2
import numpy as np
from jaxtyping import Float32, Int, UInt8


class IngestError(ValueError):
    """Input data that cannot be ingested; the message names the file and the field or codec."""


def _fourcc(cap: cv2.VideoCapture) -> str:
    code = int(cap.get(cv2.CAP_PROP_FOURCC))
    return "".join(chr((code >> 8 * i) & 0xFF) for i in range(4)).strip("\x00") or "?"


def _undecodable(path: Path, fourcc: str) -> str:
    hint = (
        "AV1 needs an OpenCV whose FFmpeg has an AV1 decoder (opencv-python-headless >= 5.1 from PyPI has dav1d)"
        if fourcc.lower().startswith("av01")
        else "OpenCV's FFmpeg has no working decoder for this stream, or the stream is damaged"
    )
    return f"{path}: undecodable video (codec {fourcc}): not one frame decodes; {hint}"


class VideoCursor:
    """Reads one video file front to back; `take(start, n)` returns frames start..start+n-1 (RGB uint8).

    Several episodes packed in one file (LeRobot v3.0) are taken in order without re-decoding the file from the
    start each time; asking for an earlier frame reopens it.
    """

    def __init__(self, path: str | os.PathLike[str]):
        self.path = Path(path)
        if not self.path.is_file():
            raise IngestError(f"{self.path}: video file not found")
        self.undecodable: str | None = None  # set once the first frame fails: every later take says the same
        self._open()

    def _open(self) -> None:
        self.cap = cv2.VideoCapture(str(self.path))
        if not self.cap.isOpened():
            raise IngestError(f"{self.path}: OpenCV cannot open this video (container or codec unsupported)")
        self.fps = float(self.cap.get(cv2.CAP_PROP_FPS)) or 0.0
        self.next = 0  # index of the frame the next read returns

    def take(self, start: int, n: int) -> UInt8[np.ndarray, "n H W 3"]:
        if self.undecodable:
            raise IngestError(self.undecodable)
        if start < self.next:
            self.cap.release()
            self._open()
        while self.next < start:
            if not self.cap.grab():
                if self.next == 0:
                    self.undecodable = _undecodable(self.path, _fourcc(self.cap))
                    raise IngestError(self.undecodable)
                raise IngestError(
                    f"{self.path}: ends at frame {self.next}, before frame {start} (codec {_fourcc(self.cap)})"
                )
            self.next += 1
        frames = []
        for _ in range(n):
            ok, bgr = self.cap.read()
            if not ok:
                break
            frames.append(bgr[..., ::-1])
            self.next += 1
        if len(frames) < n:
            if self.next == 0:
                self.undecodable = _undecodable(self.path, _fourcc(self.cap))
                raise IngestError(self.undecodable)
            raise IngestError(
                f"{self.path}: ends at frame {self.next}; frames {start}..{start + n - 1} were asked for "
                f"(codec {_fourcc(self.cap)})"
            )
        return np.ascontiguousarray(np.stack(frames))

    def read_all(self) -> UInt8[np.ndarray, "T H W 3"]:
        frames = []
        while True:
            ok, bgr = self.cap.read()
            if not ok:
                break
            frames.append(bgr[..., ::-1])
            self.next += 1
        if not frames:
            raise IngestError(_undecodable(self.path, _fourcc(self.cap)))
        return np.ascontiguousarray(np.stack(frames))

    def close(self) -> None:
        self.cap.release()


def square_resize(frames: UInt8[np.ndarray, "T H W 3"], size: int) -> UInt8[np.ndarray, "T size size 3"]:
    """Centre-crop to a square, then resize to `size` x `size` (area interpolation when shrinking)."""
    _, h, w, _ = frames.shape
    s = min(h, w)
    y, x = (h - s) // 2, (w - s) // 2
    interp = cv2.INTER_AREA if s >= size else cv2.INTER_LINEAR
    return np.stack([cv2.resize(f[y : y + s, x : x + s], (size, size), interpolation=interp) for f in frames])


def resample_indices(n: int, src_fps: float, dst_fps: float) -> Int[np.ndarray, " m"]:
    """Source frame indices for a `dst_fps` stream over `n` frames at `src_fps`: the frame at or before each tick."""
    if src_fps <= 0 or dst_fps <= 0:
        raise IngestError(f"fps: expected positive rates, got source {src_fps} and target {dst_fps}")
    ticks = np.arange(0.0, n / src_fps - 1e-9, 1.0 / dst_fps)
    return np.minimum(np.floor(ticks * src_fps + 1e-6).astype(np.int64), n - 1)


def resample_actions(
    actions: Float32[np.ndarray, "T A"], idx: Int[np.ndarray, " m"], mode: str, gripper_last: bool = True
) -> Float32[np.ndarray, "m A"]:
    """Actions at the kept steps. "absolute": the action at each kept step. "delta": the sum of the source deltas
    from each kept step to the next (the motion the new step must make); a last gripper dimension is a command,
    not a delta, so it takes the value at the end of the interval."""
    if mode == "absolute":
        return actions[idx].astype(np.float32)
    if mode != "delta":
        raise IngestError(f"ingest.actions: expected 'delta' or 'absolute', got {mode!r}")
    ends = np.append(idx[1:], len(actions))
    out = np.stack([actions[a:b].sum(0) for a, b in zip(idx, ends, strict=True)]).astype(np.float32)
    if gripper_last:
        out[:, -1] = actions[ends - 1, -1]
    return out
