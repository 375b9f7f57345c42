"""Write, read and validate episodes as MCAP files (zstd-compressed chunks, JSON-encoded messages).

Every failure on read raises `EpisodeError` with the file name and the topic (or metadata field) at fault.
Encoding is deterministic: the same episode gives the same bytes, so artifact hashes are reproducible.
"""

from __future__ import annotations

import base64
import io
import json
import os
import uuid
from collections import deque
from collections.abc import Iterable, Iterator, Sequence
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path
from typing import Any

import cv2
import numpy as np
from mcap.reader import make_reader
from mcap.well_known import MessageEncoding, SchemaEncoding
from mcap.writer import CompressionType, Writer

from vipra_jax.data.episode import (
    ACTION_JSON_SCHEMA,
    ACTION_SCHEMA_NAME,
    ACTION_TOPIC,
    FRAME_FORMATS,
    IMAGE_JSON_SCHEMA,
    IMAGE_SCHEMA_NAME,
    META_TYPES,
    METADATA_NAME,
    NULLABLE_META,
    PROPRIO_JSON_SCHEMA,
    PROPRIO_SCHEMA_NAME,
    PROPRIO_TOPIC,
    RAW_IMAGE_SCHEMA_NAME,
    SCHEMA_VERSION,
    Episode,
    EpisodeError,
    EpisodeMeta,
    check_episode,
    image_topic,
)

MCAP_MAGIC = b"\x89MCAP0\r\n"
LIBRARY = "vipra-jax"
DEFAULT_CHUNK_BYTES = 1 << 20
_FRAME_MAGIC = {"png": b"\x89PNG\r\n\x1a\n", "jpeg": b"\xff\xd8\xff"}  # leading bytes of each FRAME_FORMATS entry


# How far apart the log times of one step's camera, action and proprio messages may be, as a fraction of the step
# period 1/fps: half a step, the most that still pairs each message with its nearest step
STEP_TIME_TOLERANCE = 0.5


def _require_regular(path: Path) -> None:
    """Refuse at once what is not a regular file: reading a device (/dev/zero) or a FIFO would never end."""
    if not path.exists():
        raise EpisodeError(f"{path}: no such file")
    if not path.is_file():
        raise EpisodeError(f"{path}: not a regular file (a directory, device or FIFO); an episode is an .mcap file")


def _stamp(step: int, fps: float) -> int:
    return round(step * 1e9 / fps)


def encode_jpeg(frame: np.ndarray, quality: int) -> bytes:
    ok, buf = cv2.imencode(".jpg", frame[..., ::-1], [cv2.IMWRITE_JPEG_QUALITY, int(quality)])
    if not ok:
        raise EpisodeError(f"frame of shape {frame.shape}: OpenCV could not JPEG-encode it")
    return buf.tobytes()


def encode_png(frame: np.ndarray) -> bytes:
    """Lossless; zlib level and filter are fixed, so the bytes depend only on the pixels."""
    ok, buf = cv2.imencode(".png", frame[..., ::-1], [cv2.IMWRITE_PNG_COMPRESSION, 3])
    if not ok:
        raise EpisodeError(f"frame of shape {frame.shape}: OpenCV could not PNG-encode it")
    return buf.tobytes()


def encode_frame(frame: np.ndarray, frame_format: str, jpeg_quality: int = 90) -> bytes:
    """One RGB uint8 frame as `frame_format` bytes (one of FRAME_FORMATS)."""
    if frame_format == "png":
        return encode_png(frame)
    if frame_format == "jpeg":
        return encode_jpeg(frame, jpeg_quality)
    raise EpisodeError(f"frame_format: expected one of {list(FRAME_FORMATS)}, got {frame_format!r}")


def _meta_record(ep: Episode) -> dict[str, str]:
    m = ep.meta
    h, w = ep.image_hw
    record = {
        "schema_version": SCHEMA_VERSION,
        "task": m.task,
        "instruction": m.instruction,
        "embodiment": m.embodiment,
        "fps": float(m.fps),
        "seed": m.seed,
        "success": m.success,
        "camera": m.camera,
        "num_steps": ep.num_steps,
        "image_height": h,
        "image_width": w,
        "action_dim": 0 if ep.actions is None else int(ep.actions.shape[1]),
        "proprio_dim": 0 if ep.proprio is None else int(ep.proprio.shape[1]),
    }
    return {k: v if isinstance(v, str) else json.dumps(v) for k, v in record.items()}


def encode_episode(
    ep: Episode,
    *,
    frame_format: str = "png",
    jpeg_quality: int = 90,
    chunk_bytes: int = DEFAULT_CHUNK_BYTES,
    compression: str = "zstd",
) -> bytes:
    """The episode as MCAP bytes (deterministic for a given episode and settings); frames as png or jpeg."""
    check_episode(ep, where="episode")
    if frame_format not in FRAME_FORMATS:
        raise EpisodeError(f"frame_format: expected one of {list(FRAME_FORMATS)}, got {frame_format!r}")
    comp = {"zstd": CompressionType.ZSTD, "lz4": CompressionType.LZ4, "none": CompressionType.NONE}[compression]
    buf = io.BytesIO()
    w = Writer(buf, chunk_size=chunk_bytes, compression=comp)
    w.start(profile="", library=LIBRARY)
    img_ch = w.register_channel(
        image_topic(ep.meta.camera),
        MessageEncoding.JSON,
        w.register_schema(IMAGE_SCHEMA_NAME, SchemaEncoding.JSONSchema, json.dumps(IMAGE_JSON_SCHEMA).encode()),
    )
    vec_channels = []
    for topic, name, schema, field, arr in (
        (ACTION_TOPIC, ACTION_SCHEMA_NAME, ACTION_JSON_SCHEMA, "action", ep.actions),
        (PROPRIO_TOPIC, PROPRIO_SCHEMA_NAME, PROPRIO_JSON_SCHEMA, "state", ep.proprio),
    ):
        if arr is not None:
            sid = w.register_schema(name, SchemaEncoding.JSONSchema, json.dumps(schema).encode())
            vec_channels.append((w.register_channel(topic, MessageEncoding.JSON, sid), field, arr))
    w.add_metadata(METADATA_NAME, _meta_record(ep))
    for t in range(ep.num_steps):
        ns = _stamp(t, ep.meta.fps)
        img = {
            "timestamp": {"sec": ns // 10**9, "nsec": ns % 10**9},
            "frame_id": ep.meta.camera,
            "format": frame_format,
            "data": base64.b64encode(encode_frame(ep.frames[t], frame_format, jpeg_quality)).decode(),
        }
        w.add_message(img_ch, log_time=ns, publish_time=ns, data=json.dumps(img).encode(), sequence=t)
        for ch, field, arr in vec_channels:
            # float32 -> float64 repr -> float32 is exact, so actions round-trip bit for bit.
            msg = {"step": t, field: [float(x) for x in arr[t]]}
            w.add_message(ch, log_time=ns, publish_time=ns, data=json.dumps(msg, allow_nan=False).encode(), sequence=t)
    w.finish()
    return buf.getvalue()


def write_bytes_atomic(path: str | os.PathLike[str], data: bytes, *, overwrite: bool = False) -> Path:
    """Write via a temporary file + rename; refuses to replace an existing file unless `overwrite`."""
    path = Path(path)
    if path.exists() and not overwrite:
        raise FileExistsError(f"{path}: exists; refusing to overwrite it (pass overwrite=True)")
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.{uuid.uuid4().hex[:8]}.tmp")
    with open(tmp, "wb") as f:
        f.write(data)
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, path)
    return path


def write_episode(path: str | os.PathLike[str], ep: Episode, *, overwrite: bool = False, **encode_kw: Any) -> Path:
    return write_bytes_atomic(path, encode_episode(ep, **encode_kw), overwrite=overwrite)


# ------------------------------------------------------------------------------------------ reading


def _parse_meta(path: Path, record: dict[str, str]) -> tuple[EpisodeMeta, dict[str, int]]:
    where = f"{path}: metadata {METADATA_NAME!r}"
    sizes = {}
    for key in ("schema_version", "num_steps", "image_height", "image_width", "action_dim", "proprio_dim"):
        if key not in record:
            raise EpisodeError(f"{where}: missing field {key!r}")
        try:
            sizes[key] = int(json.loads(record[key]))
        except (ValueError, TypeError):
            raise EpisodeError(f"{where}: field {key!r}: expected an integer, got {record[key]!r}") from None
    if sizes["schema_version"] != SCHEMA_VERSION:
        raise EpisodeError(f"{where}: schema_version {sizes['schema_version']}, this reader knows {SCHEMA_VERSION}")
    values: dict[str, Any] = {}
    for key, tp in META_TYPES.items():
        if key not in record:
            raise EpisodeError(f"{where}: missing field {key!r}")
        raw = record[key]
        try:
            if raw == "null" and key in NULLABLE_META:
                values[key] = None
            elif tp is str:
                values[key] = raw
            elif tp is bool:
                values[key] = {"true": True, "false": False}[raw]
            else:
                values[key] = tp(json.loads(raw))
        except (KeyError, ValueError, TypeError):
            raise EpisodeError(f"{where}: field {key!r}: expected {tp.__name__}, got {raw!r}") from None
    return EpisodeMeta(**values), sizes


def _check_channel(path: Path, channels: dict[str, tuple[str, str, str]], topic: str, schema_name: str) -> None:
    if topic not in channels:
        raise EpisodeError(f"{path}: {topic}: channel missing (have {sorted(channels) or 'none'})")
    got_schema, got_schema_enc, got_msg_enc = channels[topic]
    if (got_schema, got_schema_enc, got_msg_enc) != (schema_name, SchemaEncoding.JSONSchema, MessageEncoding.JSON):
        raise EpisodeError(
            f"{path}: {topic}: wrong schema: expected {schema_name!r} ({SchemaEncoding.JSONSchema}/"
            f"{MessageEncoding.JSON}), got {got_schema!r} ({got_schema_enc}/{got_msg_enc})"
        )


# The image layouts a camera topic may hold: Foxglove's CompressedImage or RawImage, as JSON (jsonschema) or as
# protobuf (the Foxglove SDK's native channels); (schema name, schema encoding, message encoding) -> layout.
IMAGE_LAYOUTS = {
    (IMAGE_SCHEMA_NAME, SchemaEncoding.JSONSchema, MessageEncoding.JSON): "compressed/json",
    (IMAGE_SCHEMA_NAME, SchemaEncoding.Protobuf, MessageEncoding.Protobuf): "compressed/protobuf",
    (RAW_IMAGE_SCHEMA_NAME, SchemaEncoding.JSONSchema, MessageEncoding.JSON): "raw/json",
    (RAW_IMAGE_SCHEMA_NAME, SchemaEncoding.Protobuf, MessageEncoding.Protobuf): "raw/protobuf",
}
# RawImage encodings -> (channels, whether the channel order is BGR)
RAW_ENCODINGS = {"rgb8": (3, False), "bgr8": (3, True), "rgba8": (4, False), "bgra8": (4, True), "mono8": (1, False)}


def _image_layout(path: Path, channels: dict[str, tuple[str, str, str]], topic: str) -> str:
    if topic not in channels:
        raise EpisodeError(f"{path}: {topic}: channel missing (have {sorted(channels) or 'none'})")
    layout = IMAGE_LAYOUTS.get(channels[topic])
    if layout is None:
        known = ", ".join(f"{n} ({se}/{me})" for n, se, me in IMAGE_LAYOUTS)
        got_schema, got_schema_enc, got_msg_enc = channels[topic]
        raise EpisodeError(
            f"{path}: {topic}: wrong schema: expected one of {known}, "
            f"got {got_schema!r} ({got_schema_enc}/{got_msg_enc})"
        )
    return layout


def _channel_kinds(summary) -> dict[str, tuple[str, str, str]]:
    """topic -> (schema name, schema encoding, message encoding) of every channel of a file's summary."""
    return {
        ch.topic: (
            summary.schemas[ch.schema_id].name if ch.schema_id in summary.schemas else "",
            summary.schemas[ch.schema_id].encoding if ch.schema_id in summary.schemas else "",
            ch.message_encoding,
        )
        for ch in summary.channels.values()
    }


def _image_decoder(path: Path, summary, channels: dict[str, tuple[str, str, str]], topic: str) -> _ImageDecoder:
    layout = _image_layout(path, channels, topic)
    schema = next(summary.schemas.get(c.schema_id) for c in summary.channels.values() if c.topic == topic)
    return _ImageDecoder(path, topic, layout, schema)


class _ImageDecoder:
    """Message bytes of an image topic -> its fields (format/data, or width/height/encoding/step/data)."""

    def __init__(self, path: Path, topic: str, layout: str, schema: Any):
        self.path, self.topic, self.layout = path, topic, layout
        self._proto = None
        if layout.endswith("/protobuf"):
            from mcap_protobuf.decoder import DecoderFactory  # noqa: PLC0415 (protobuf loads only when needed)

            try:
                self._proto = DecoderFactory().decoder_for(MessageEncoding.Protobuf, schema)
            except Exception as e:
                raise EpisodeError(f"{path}: {topic}: its protobuf schema cannot be loaded ({e})") from None

    def fields(self, step: int, data: bytes) -> dict[str, Any]:
        where = f"{self.path}: {self.topic}: step {step}"
        if self._proto is None:
            payload = _json_payload(self.path, self.topic, step, data)
            try:
                payload["data"] = base64.b64decode(payload["data"], validate=True)
            except (KeyError, ValueError, TypeError):
                raise EpisodeError(f"{where}: field 'data' is not base64 image data") from None
            return payload
        try:
            msg = self._proto(data)
        except Exception as e:
            raise EpisodeError(f"{where}: not a protobuf {self.layout.split('/')[0]} image ({e})") from None
        keys = (
            ("format", "data")
            if self.layout.startswith("compressed")
            else ("width", "height", "encoding", "step", "data")
        )
        return {k: getattr(msg, k) for k in keys}

    def frame(self, step: int, data: bytes, hw: tuple[int, int]) -> np.ndarray:
        payload = self.fields(step, data)
        if self.layout.startswith("raw"):
            return _decode_raw(f"{self.path}: {self.topic}: step {step}", payload, hw)
        return _decode_frame(self.path, self.topic, step, payload, hw)


def _decode_raw(where: str, payload: dict[str, Any], hw: tuple[int, int]) -> np.ndarray:
    enc = payload.get("encoding")
    if enc not in RAW_ENCODINGS:
        raise EpisodeError(f"{where}: field 'encoding': expected one of {list(RAW_ENCODINGS)}, got {enc!r}")
    c, bgr = RAW_ENCODINGS[enc]
    w, h, step, data = payload.get("width"), payload.get("height"), payload.get("step"), payload["data"]
    if (h, w) != hw:
        raise EpisodeError(f"{where}: wrong image size {w}x{h} (WxH), metadata says {hw[1]}x{hw[0]}")
    if not isinstance(step, int) or step < w * c or len(data) != step * h:
        raise EpisodeError(f"{where}: field 'step' {step!r} and {len(data)} data bytes do not hold {w}x{h} {enc}")
    img = np.frombuffer(data, np.uint8).reshape(h, step)[:, : w * c].reshape(h, w, c)
    if c == 1:
        img = np.repeat(img, 3, axis=2)
    img = img[..., :3]
    return np.ascontiguousarray(img[..., ::-1] if bgr else img)


def _decode_frame(path: Path, topic: str, step: int, payload: dict[str, Any], hw: tuple[int, int]) -> np.ndarray:
    where = f"{path}: {topic}: step {step}"
    fmt = payload.get("format")
    if fmt == "jpg":  # Foxglove's docs name the format "jpeg"; some writers say "jpg"
        fmt = "jpeg"
    if fmt not in FRAME_FORMATS:
        raise EpisodeError(f"{where}: field 'format': expected one of {list(FRAME_FORMATS)}, got {fmt!r}")
    data = payload["data"]
    if not data.startswith(_FRAME_MAGIC[fmt]):
        raise EpisodeError(f"{where}: field 'format' says {fmt!r}, but 'data' is not {fmt} data")
    # IMREAD_COLOR reads both formats; a png must hold 8-bit RGB, which IMREAD_COLOR gives back unchanged.
    bgr = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR)
    if bgr is None:
        raise EpisodeError(f"{where}: {fmt} data does not decode")
    if bgr.shape[:2] != hw:
        raise EpisodeError(
            f"{where}: wrong image size {bgr.shape[1]}x{bgr.shape[0]} (WxH), metadata says {hw[1]}x{hw[0]}"
        )
    return np.ascontiguousarray(bgr[..., ::-1])


def _open_episode(path: Path, f) -> tuple[Any, Any, EpisodeMeta, dict[str, int]]:
    """Check the magic bytes, read the summary and the episode's metadata record: (reader, summary, meta, sizes)."""
    try:
        size = path.stat().st_size
    except FileNotFoundError:
        raise EpisodeError(f"{path}: no such file") from None
    head = f.read(len(MCAP_MAGIC))
    f.seek(max(0, size - len(MCAP_MAGIC)))
    tail = f.read()
    if head != MCAP_MAGIC:
        raise EpisodeError(f"{path}: not an MCAP file (bad leading magic)")
    if size < 2 * len(MCAP_MAGIC) or tail != MCAP_MAGIC:
        raise EpisodeError(f"{path}: truncated MCAP file (no trailing magic; was the write interrupted?)")
    f.seek(0)
    try:
        reader = make_reader(f)
        summary = reader.get_summary()
        records = [m for m in reader.iter_metadata() if m.name == METADATA_NAME]
    except Exception as e:  # the mcap library raises many types for damaged records
        raise EpisodeError(f"{path}: damaged MCAP summary ({type(e).__name__}: {e})") from None
    if summary is None:
        raise EpisodeError(f"{path}: MCAP file has no summary section")
    if len(records) != 1:
        raise EpisodeError(f"{path}: metadata {METADATA_NAME!r}: expected exactly one record, found {len(records)}")
    meta, sizes = _parse_meta(path, dict(records[0].metadata))
    return reader, summary, meta, sizes


def read_episode_meta(path: str | os.PathLike[str]) -> tuple[EpisodeMeta, int]:
    """An episode file's metadata and number of steps, without reading its messages."""
    path = Path(path)
    _require_regular(path)
    with open(path, "rb") as f:
        _, _, meta, sizes = _open_episode(path, f)
    return meta, sizes["num_steps"]


def read_episode_sizes(path: str | os.PathLike[str]) -> dict[str, int]:
    """num_steps, image_height, image_width, action_dim, proprio_dim of an episode file, from its metadata."""
    path = Path(path)
    _require_regular(path)
    with open(path, "rb") as f:
        return dict(_open_episode(path, f)[3])


def read_episode(path: str | os.PathLike[str], *, time_tolerance: float | None = None) -> Episode:
    """Read and validate one episode file; raises EpisodeError naming the file and topic on any problem.

    With `time_tolerance` (a fraction of the step period 1/fps), step t's messages on every topic must carry log
    times within that of each other, message sequence numbers (where a writer set them) must rise with log time,
    and an image's own `timestamp` (where it has one) must be its log time: channels that disagree in time (a
    camera step out of order, actions stamped late) are refused rather than paired with the wrong frame.
    """
    path = Path(path)
    _require_regular(path)
    with open(path, "rb") as f:
        reader, summary, meta, sizes = _open_episode(path, f)
        channels = _channel_kinds(summary)
        img_topic = image_topic(meta.camera)
        decoder = _image_decoder(path, summary, channels, img_topic)
        wanted = {img_topic: IMAGE_SCHEMA_NAME}
        if sizes["action_dim"]:
            wanted[ACTION_TOPIC] = ACTION_SCHEMA_NAME
        if sizes["proprio_dim"]:
            wanted[PROPRIO_TOPIC] = PROPRIO_SCHEMA_NAME
        for topic, schema_name in wanted.items():
            if topic != img_topic:
                _check_channel(path, channels, topic, schema_name)

        # step t of a topic is its t-th message in log-time order (writers number sequences from 0 or 1, or not at
        # all); (log time, sequence) breaks no tie, so two messages of one topic at one log time are refused
        by_topic: dict[str, list[tuple[int, int, bytes]]] = {t: [] for t in wanted}
        topic = "?"
        try:
            for _schema, channel, message in reader.iter_messages(topics=list(wanted)):
                topic = channel.topic
                by_topic[topic].append((message.log_time, message.sequence, message.data))
        except Exception as e:
            raise EpisodeError(f"{path}: {topic}: damaged MCAP data ({type(e).__name__}: {e})") from None

    n = sizes["num_steps"]
    hw = (sizes["image_height"], sizes["image_width"])
    ordered: dict[str, list[bytes]] = {}
    for topic, msgs in by_topic.items():
        if len(msgs) != n:
            raise EpisodeError(f"{path}: {topic}: {len(msgs)} messages, metadata says num_steps={n}")
        msgs.sort(key=lambda m: (m[0], m[1]))
        for a, b in zip(msgs, msgs[1:], strict=False):
            if a[0] == b[0]:
                raise EpisodeError(
                    f"{path}: {topic}: two messages at log time {a[0]} ns: steps are ordered by log time, "
                    "so each step needs its own"
                )
        ordered[topic] = [m[2] for m in msgs]
    if time_tolerance is not None:
        _check_times(path, by_topic, img_topic, meta.fps, time_tolerance, decoder)
    frames = np.stack([decoder.frame(t, d, hw) for t, d in enumerate(ordered[img_topic])])
    vectors = {
        t: [(i, _json_payload(path, t, i, d)) for i, d in enumerate(ordered[t])] for t in ordered if t != img_topic
    }
    actions = _vectors(path, ACTION_TOPIC, "action", vectors.get(ACTION_TOPIC), sizes["action_dim"])
    proprio = _vectors(path, PROPRIO_TOPIC, "state", vectors.get(PROPRIO_TOPIC), sizes["proprio_dim"])
    try:
        return Episode(frames=frames, actions=actions, proprio=proprio, meta=meta)
    except EpisodeError as e:
        raise EpisodeError(f"{path}: {e}") from None


def _check_times(
    path: Path,
    by_topic: dict[str, list[tuple[int, int, bytes]]],
    img_topic: str,
    fps: float,
    tolerance: float,
    decoder: _ImageDecoder,
) -> None:
    """Every topic's step t at one log time (within `tolerance` of a step period), sequences in log-time order."""
    limit_ns = tolerance * 1e9 / fps
    cam = [m[0] for m in by_topic[img_topic]]
    for topic, msgs in by_topic.items():
        seqs = [m[1] for m in msgs]
        if any(seqs) and any(b <= a for a, b in zip(seqs, seqs[1:], strict=False)):
            i = next(i for i, (a, b) in enumerate(zip(seqs, seqs[1:], strict=False)) if b <= a)
            raise EpisodeError(
                f"{path}: {topic}: steps {i} and {i + 1} in log-time order have sequence numbers {seqs[i]} and "
                f"{seqs[i + 1]}: the messages' log times are out of order"
            )
        if topic == img_topic:
            continue
        for t, (stamp, _, _) in enumerate(msgs):
            if abs(stamp - cam[t]) > limit_ns:
                raise EpisodeError(
                    f"{path}: {topic}: step {t} is logged at {stamp / 1e9:.6f} s, its camera frame at "
                    f"{cam[t] / 1e9:.6f} s: more than {tolerance:g} of a step (1/{fps:g} s) apart; every channel "
                    "needs one log time per step"
                )
    if not decoder.layout.endswith("/protobuf"):  # JSON images: their own timestamp, where written, is the log time
        for t, (stamp, _, data) in enumerate(by_topic[img_topic]):
            ts = _json_payload(path, img_topic, t, data).get("timestamp")
            if isinstance(ts, dict) and isinstance(ts.get("sec"), int) and isinstance(ts.get("nsec"), int):
                own = ts["sec"] * 10**9 + ts["nsec"]
                if abs(own - stamp) > limit_ns:
                    raise EpisodeError(
                        f"{path}: {img_topic}: step {t}: the image's timestamp {own / 1e9:.6f} s is not its log time "
                        f"{stamp / 1e9:.6f} s (within {tolerance:g} of a step): frames are out of order"
                    )


def _json_payload(path: Path, topic: str, step: int, data: bytes) -> dict[str, Any]:
    try:
        payload = json.loads(data)
    except (json.JSONDecodeError, UnicodeDecodeError) as e:
        raise EpisodeError(f"{path}: {topic}: step {step}: message is not valid JSON ({e})") from None
    if not isinstance(payload, dict):
        raise EpisodeError(f"{path}: {topic}: step {step}: expected a JSON object, got {type(payload).__name__}")
    return payload


def read_frames(path: str | os.PathLike[str], steps) -> np.ndarray:
    """Frames `steps` (step indices, any order, repeats allowed) of an episode file, decoding only those images."""
    path = Path(path)
    want = np.asarray(steps, np.int64)
    _require_regular(path)
    with open(path, "rb") as f:
        reader, _, meta, sizes = _open_episode(path, f)
        n, hw = sizes["num_steps"], (sizes["image_height"], sizes["image_width"])
        if want.size and (want.min() < 0 or want.max() >= n):
            raise EpisodeError(f"{path}: frames {want.min()}..{want.max()} asked for, the episode has {n} steps")
        needed, got = set(want.tolist()), {}
        topic = image_topic(meta.camera)
        summary = reader.get_summary()
        decoder = _image_decoder(path, summary, _channel_kinds(summary), topic)
        try:
            # log-time order, as read_episode (iter_messages yields log-time order by default)
            for step, (_schema, _channel, message) in enumerate(reader.iter_messages(topics=[topic])):
                if step in needed:
                    got[step] = decoder.frame(step, message.data, hw)
                    if len(got) == len(needed):
                        break
        except EpisodeError:
            raise
        except Exception as e:
            raise EpisodeError(f"{path}: {topic}: damaged MCAP data ({type(e).__name__}: {e})") from None
    missing = needed - set(got)
    if missing:
        raise EpisodeError(f"{path}: {topic}: no message for step {min(missing)}")
    return np.stack([got[int(s)] for s in want])


def _vectors(path: Path, topic: str, field: str, msgs: list[tuple[int, dict]] | None, dim: int) -> np.ndarray | None:
    if msgs is None:
        return None
    rows = []
    for step, payload in msgs:
        if "step" in payload and payload["step"] != step:  # optional; where present it must agree with log time
            raise EpisodeError(
                f"{path}: {topic}: the message at log-time position {step} says step {payload['step']!r}"
            )
        vec = payload.get(field)
        if not isinstance(vec, list) or len(vec) != dim or not all(isinstance(x, int | float) for x in vec):
            raise EpisodeError(f"{path}: {topic}: step {step}: field {field!r}: expected {dim} numbers, got {vec!r}")
        row = np.asarray(vec, dtype=np.float64)
        if not np.isfinite(row).all():
            raise EpisodeError(f"{path}: {topic}: step {step}: non-finite value in {field!r}: {vec}")
        rows.append(row.astype(np.float32))
    return np.stack(rows)


def validate_episode(path: str | os.PathLike[str], action_dim: int = 0) -> Episode:
    """Check `path` as `vipra episodes validate` does: its metadata record and every JSON message against the
    shipped JSON Schema (`episode_schema.py`), then everything `read_episode` checks, with the channels agreeing in
    time (`STEP_TIME_TOLERANCE`), and square frames (the format's, docs/data_format.md); with `action_dim` > 0, an
    episode with actions must have that many per step. Returns the episode or raises EpisodeError."""
    from vipra_jax.data.episode_schema import check_against_schema  # noqa: PLC0415 (jsonschema loads only here)

    path = Path(path)
    _require_regular(path)
    with open(path, "rb") as f:
        reader, summary, meta, sizes = _open_episode(path, f)
        record = next(dict(m.metadata) for m in reader.iter_metadata() if m.name == METADATA_NAME)
        check_against_schema(f"{path}: metadata {METADATA_NAME!r}", "metadata", record)
        parts = {image_topic(meta.camera): "image", ACTION_TOPIC: "action", PROPRIO_TOPIC: "proprio"}
        json_topics = [
            ch.topic for ch in summary.channels.values() if ch.topic in parts and ch.message_encoding == "json"
        ]
        try:
            steps = dict.fromkeys(json_topics, 0)
            for _schema, channel, message in reader.iter_messages(topics=json_topics):
                t = channel.topic
                where = f"{path}: {t}: message {steps[t]} in log-time order"
                check_against_schema(where, parts[t], _json_payload(path, t, steps[t], message.data))
                steps[t] += 1
        except EpisodeError:
            raise
        except Exception as e:
            raise EpisodeError(f"{path}: damaged MCAP data ({type(e).__name__}: {e})") from None
    if sizes["image_height"] != sizes["image_width"]:
        raise EpisodeError(
            f"{path}: metadata {METADATA_NAME!r}: frames are {sizes['image_width']}x{sizes['image_height']} (WxH); "
            "the format's frames are square (crop them, as `vipra ingest lerobot` does)"
        )
    ep = read_episode(path, time_tolerance=STEP_TIME_TOLERANCE)
    if action_dim and ep.actions is not None and ep.actions.shape[1] != action_dim:
        raise EpisodeError(
            f"{path}: metadata {METADATA_NAME!r}: field 'action_dim': {ep.actions.shape[1]}, expected {action_dim} "
            "(7-D end-effector deltas and gripper; --action-dim 0 accepts any)"
        )
    return ep


def episode_paths(root: str | os.PathLike[str]) -> list[Path]:
    """The episode files under a directory, in a stable order."""
    root = Path(root)
    if not root.is_dir():
        raise EpisodeError(f"{root}: not a directory of episodes")
    return sorted(root.rglob("*.mcap"))


def read_episodes(paths: Iterable[str | os.PathLike[str]]) -> list[Episode]:
    return [read_episode(p) for p in paths]


def iter_episodes(paths: Iterable[str | os.PathLike[str]], *, workers: int = 4, ahead: int = 8) -> Iterator[Episode]:
    """The episodes of `paths` in order, decoded on `workers` threads at most `ahead` files ahead of the consumer.

    File reads, zstd and OpenCV's decoders release the GIL, so files decode in parallel; memory holds at most
    `ahead` decoded episodes. An unreadable file raises its EpisodeError when the consumer reaches it.
    """
    paths = list(paths)
    pool = ThreadPoolExecutor(max_workers=max(1, workers), thread_name_prefix="read_episode")
    pending: deque = deque()
    try:
        nxt = 0
        for _ in range(len(paths)):
            while nxt < len(paths) and len(pending) < max(1, ahead):
                pending.append(pool.submit(read_episode, paths[nxt]))
                nxt += 1
            yield pending.popleft().result()
    finally:
        for fut in pending:
            fut.cancel()
        pool.shutdown(wait=False, cancel_futures=True)


def write_episodes(root: str | os.PathLike[str], episodes: Sequence[Episode], **encode_kw: Any) -> list[Path]:
    """Write `episodes` as `root/episode_000000.mcap`, ... (refuses to overwrite)."""
    return [write_episode(Path(root) / f"episode_{i:06d}.mcap", ep, **encode_kw) for i, ep in enumerate(episodes)]
