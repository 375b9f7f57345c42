"""Outside episodes -> MCAP episodes in a `videos` or `demos` artifact, streamed one episode at a time.

A source (`lerobot.LeRobotDataset.episodes()`, `video_folder.clips()`) yields `SourceEpisode`s or the
`IngestError` of an episode it could not read. Here each one is resampled to the target rate (LeRobot: to
`data.fps`, actions summed or picked per `ingest.actions`; raw video: every `ingest.video_stride`-th frame),
centre-cropped and resized to `data.image_size`, checked and written. A bounded prefetch queue decodes the next
`ingest.runtime.prefetch` episodes on a thread while one is written, so memory holds a few episodes, never the dataset.
Bad episodes are skipped and listed in the manifest (`skipped`, `skipped_reasons`), or stop the ingest
(`ingest.on_error refuse`); nothing is written to the store unless the whole ingest succeeds.
"""

from __future__ import annotations

import hashlib
import json
import queue
import threading
from collections.abc import Callable, Iterable, Iterator, Mapping
from pathlib import Path
from typing import Any

import numpy as np

from vipra_jax.artifacts import Artifact, Store
from vipra_jax.code_version import CodeVersion
from vipra_jax.config import Config, hashed
from vipra_jax.data.episode import Episode, EpisodeError, EpisodeMeta
from vipra_jax.data.lerobot import SourceEpisode
from vipra_jax.data.mcap_io import encode_episode
from vipra_jax.data.video_io import IngestError, resample_actions, resample_indices, square_resize

SCHEMA_VERSION = 1  # the layout of the artifact: episodes/*.mcap + index.json, as `collect` writes it
_END = object()


def prefetch(items: Iterable, depth: int) -> Iterator:
    """`items`, produced on a background thread at most `depth` ahead of the consumer (exceptions re-raised)."""
    if depth < 1:
        yield from items
        return
    q: queue.Queue = queue.Queue(maxsize=depth)
    stop = threading.Event()

    def work():
        try:
            for item in items:
                while not stop.is_set():
                    try:
                        q.put((True, item), timeout=0.1)
                        break
                    except queue.Full:
                        continue
                if stop.is_set():
                    return
        except BaseException as e:  # noqa: BLE001 (handed to the consumer)
            q.put((False, e))
            return
        q.put((True, _END))

    t = threading.Thread(target=work, daemon=True)
    t.start()
    try:
        while True:
            ok, item = q.get()
            if not ok:
                raise item
            if item is _END:
                return
            yield item
    finally:
        stop.set()
        t.join(timeout=5)


# Metadata and tables are hashed whole; a large video by its size and its first and last MiB (a re-encode or a
# replaced file changes those; hashing every byte of a terabyte of video on each ingest would not be cheap).
WHOLE_SUFFIXES = frozenset({".json", ".jsonl", ".parquet", ".csv", ".txt", ".yaml", ".yml", ".md"})
WHOLE_BYTES = 8 << 20
EDGE_BYTES = 1 << 20


def _file_digest(p: Path, size: int) -> str:
    h = hashlib.sha256()
    with open(p, "rb") as f:
        if size <= WHOLE_BYTES or p.suffix.lower() in WHOLE_SUFFIXES:
            for block in iter(lambda: f.read(1 << 20), b""):
                h.update(block)
        else:
            h.update(f.read(EDGE_BYTES))
            f.seek(size - EDGE_BYTES)
            h.update(f.read(EDGE_BYTES))
    return h.hexdigest()


def fingerprint(root: str | Path) -> str:
    """sha256 over the dataset's files: relative path, size and content (`_file_digest`), so an edited task string
    of the same length, a replaced parquet or video gives a new artifact id, not a stale cache hit."""
    root = Path(root)
    h = hashlib.sha256()
    for p in sorted(x for x in root.rglob("*") if x.is_file()):
        size = p.stat().st_size
        h.update(f"{p.relative_to(root).as_posix()}\0{size}\0{_file_digest(p, size)}\n".encode())
    return h.hexdigest()


def to_episode(src: SourceEpisode, cfg: Config, kind: str, source_format: str) -> Episode:
    """Resample, resize and check one source episode; an `IngestError` names it when it cannot be used."""
    c = cfg.ingest
    n = len(src.frames)
    if source_format == "videos":
        idx = np.arange(0, n, max(1, c.video_stride))
        fps = src.fps / max(1, c.video_stride)
    else:
        idx = resample_indices(n, src.fps, cfg.data.fps)
        fps = cfg.data.fps
    if len(idx) < c.min_steps:
        raise IngestError(
            f"{src.name}: {len(idx)} steps after resampling ({n} at {src.fps:g} fps), fewer than "
            f"ingest.min_steps={c.min_steps}"
        )
    for what, arr in (("actions", src.actions), ("state", src.state)):
        if arr is not None and len(arr) != n:
            raise IngestError(f"{src.name}: {len(arr)} {what} rows for {n} frames")
    actions = None
    if kind == "demos":
        if src.actions is None:
            raise IngestError(f"{src.name}: a demo needs actions; set ingest.action_key")
        a = src.actions.astype(np.float32)
        if a.ndim != 2 or a.shape[1] != cfg.data.action_dim:
            raise IngestError(
                f"{src.name}: actions ({c.action_key}) have {a.shape[1:] or 'no'} dimensions per step, but "
                f"data.action_dim is {cfg.data.action_dim} (the policy's 7-D end-effector deltas and gripper)"
            )
        actions = (
            resample_actions(a, idx, c.actions, gripper_last=a.shape[1] == cfg.data.action_dim == 7)
            if source_format == "lerobot"
            else a[idx]
        )
    proprio = src.state[idx].astype(np.float32) if src.state is not None else None
    embodiment = c.embodiment or src.embodiment or ("human" if source_format == "videos" else "lerobot")
    meta = EpisodeMeta(
        task=src.task or f"{source_format}:{src.name.split('/')[0]}",
        instruction=src.instruction,
        embodiment=embodiment,
        fps=float(fps),
        seed=0,
        success=src.success,
        camera=src.camera,
    )
    try:
        return Episode(square_resize(src.frames[idx], cfg.data.image_size), actions, proprio, meta)
    except EpisodeError as e:
        raise IngestError(f"{src.name}: {e}") from None


def ingest(
    source: Iterable[SourceEpisode | IngestError],
    *,
    kind: str,
    cfg: Config,
    store: Store,
    source_info: Mapping[str, Any],
    code: CodeVersion,
    log: Callable[[str], None] = print,
    force: bool = False,
) -> Artifact:
    """Write every usable episode of `source` into a `kind` ("videos" / "demos") artifact of `store`.

    `code` is the version of the code that reads the source and writes the episodes (the caller's module, which
    imports the source readers), part of the artifact id. `force` rebuilds an artifact the store already holds.
    """
    if kind not in ("videos", "demos"):
        raise IngestError(f"kind: expected 'videos' or 'demos', got {kind!r}")
    if kind == "demos" and not cfg.ingest.keep_actions:
        raise IngestError("ingest.keep_actions false: demos need their actions (ingest as videos instead)")
    fmt = str(source_info["format"])
    config = {**hashed(cfg, ("data", "ingest")), "source": dict(source_info)}  # ingest.runtime left out

    def produce(build_dir: Path) -> dict:
        (build_dir / "episodes").mkdir()
        index, skipped = [], []
        for item in prefetch(source, cfg.ingest.runtime.prefetch):
            try:
                if isinstance(item, IngestError):
                    raise item
                ep = to_episode(item, cfg, kind, fmt)
            except IngestError as e:
                if cfg.ingest.on_error == "refuse":
                    raise
                skipped.append(str(e))
                log(f"[ingest] skipped: {e}")
                continue
            if kind == "videos":
                ep = Episode(ep.frames, None, ep.proprio, ep.meta)
            name = f"episodes/{kind}_{len(index):06d}.mcap"
            (build_dir / name).write_bytes(
                encode_episode(ep, frame_format=cfg.data.frame_format, jpeg_quality=cfg.data.jpeg_quality)
            )
            index.append(
                {
                    "file": name,
                    "source": item.name,
                    "instruction": ep.meta.instruction,
                    "steps": ep.num_steps,
                    "camera": ep.meta.camera,
                    "embodiment": ep.meta.embodiment,
                    "success": ep.meta.success,
                }
            )
        if not index:
            raise IngestError(
                f"{source_info.get('path')}: no episode could be ingested ({len(skipped)} skipped"
                + (f"; first: {skipped[0]}" if skipped else "")
                + ")"
            )
        (build_dir / "index.json").write_text(json.dumps(index, indent=1))
        return {
            "episodes": len(index),
            "steps": sum(r["steps"] for r in index),
            "skipped": len(skipped),
            "skipped_reasons": skipped[:100],
            "instructions": len({r["instruction"] for r in index}),
        }

    art, built = store.build(kind, SCHEMA_VERSION, config, {}, 0, produce, code=code, force=force)
    log(
        f"[ingest] {'built' if built else 'cache hit'} {kind}/{art.id}: {art.metrics['episodes']} episodes, "
        f"{art.metrics['skipped']} skipped -> {art.path}"
    )
    return art
