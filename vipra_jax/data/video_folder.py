"""A folder of video clips with a Something-Something-v2-style labels file, read clip by clip.

Labels: a JSON list of {"id", "label", "template", ...} (SSv2's train/validation files) or an object {id: label}.
Clip `id` is the file `DIR/<id>.<ext>` for ext in webm, mp4, avi (SSv2 ships webm). The instruction is the label
(e.g. "pushing a pen from left to right") or, with `use_template`, its template with the objects as "something".
"""

from __future__ import annotations

import json
from collections.abc import Iterator
from pathlib import Path

from vipra_jax.data.lerobot import SourceEpisode
from vipra_jax.data.video_io import IngestError, VideoCursor

EXTENSIONS = (".webm", ".mp4", ".avi")


def read_labels(path: str | Path, use_template: bool = False) -> dict[str, str]:
    """{clip id: instruction} from an SSv2-style labels file."""
    path = Path(path)
    try:
        data = json.loads(path.read_text())
    except FileNotFoundError:
        raise IngestError(f"{path}: labels file not found") from None
    except json.JSONDecodeError as e:
        raise IngestError(f"{path}: not JSON ({e})") from None
    if isinstance(data, dict):
        return {str(k): str(v) for k, v in data.items()}
    if not isinstance(data, list):
        raise IngestError(f"{path}: expected a list of {{id, label, template}} or an object {{id: label}}")
    out = {}
    key = "template" if use_template else "label"
    for i, row in enumerate(data):
        if not isinstance(row, dict) or "id" not in row or key not in row:
            raise IngestError(f"{path}: entry {i} has no 'id' and '{key}' (got {str(row)[:80]})")
        text = str(row[key])
        out[str(row["id"])] = text.replace("[", "").replace("]", "") if use_template else text
    return out


def clips(directory: str | Path, labels: dict[str, str]) -> Iterator[SourceEpisode | IngestError]:
    """Each labelled clip in id order; a missing or undecodable one is yielded as its `IngestError`."""
    directory = Path(directory)
    if not directory.is_dir():
        raise IngestError(f"{directory}: not a directory of video clips")
    for clip_id in sorted(labels, key=lambda s: (len(s), s)):
        found = [directory / f"{clip_id}{ext}" for ext in EXTENSIONS if (directory / f"{clip_id}{ext}").is_file()]
        if not found:
            yield IngestError(f"{directory}/{clip_id}.{{webm,mp4,avi}}: no video file for labelled clip {clip_id}")
            continue
        try:
            cur = VideoCursor(found[0])
            try:
                frames = cur.read_all()
                fps = cur.fps
            finally:
                cur.close()
        except IngestError as e:
            yield e
            continue
        if fps <= 0:
            yield IngestError(f"{found[0]}: the container gives no frame rate")
            continue
        yield SourceEpisode(found[0].name, frames, None, None, labels[clip_id], fps)
