"""`vipra ingest`: outside data into the artifact store as a `videos` or `demos` artifact.

    vipra ingest lerobot PATH [--kind videos|demos] [--preset P] [--ingest.camera KEY] [--ingest.action_key K]
                              [--ingest.state_key K] [--ingest.actions delta|absolute] [--ingest.keep_actions false]
    vipra ingest videos DIR --labels FILE [--ingest.video_stride 2] [--ingest.use_template true]
    vipra ingest mcap DIR [--kind videos|demos]   episode files in the project's format (docs/data_format.md)

Frames are centre-cropped and resized to `data.image_size`; LeRobot episodes are resampled to `data.fps`; bad
episodes are skipped (`ingest.on_error refuse` stops instead) and counted in the manifest. The artifact id covers
the data and ingest config and the dataset's files (their content: `fingerprint`), so re-running on the same
dataset is a cache hit and an edited one is not; `--force` rebuilds anyway.
"""

from __future__ import annotations

import argparse
import sys
from collections.abc import Sequence
from pathlib import Path

from vipra_jax import code_version as code_lib
from vipra_jax import config as config_lib
from vipra_jax.artifacts import Store
from vipra_jax.data.episode import EpisodeError
from vipra_jax.data.ingest import fingerprint, ingest
from vipra_jax.data.lerobot import LeRobotDataset
from vipra_jax.data.mcap_folder import mcap_episodes, mcap_files
from vipra_jax.data.video_folder import clips, read_labels
from vipra_jax.data.video_io import IngestError
from vipra_jax.store_env import add_store_arg, run_command, store_from_arg

# The code an ingested artifact is built by: this module and everything it imports (the source readers included).
CODE = code_lib.of_module(__name__)


def _stderr(s: str) -> None:
    print(s, file=sys.stderr)


def ingest_lerobot(path: str | Path, kind: str, cfg: config_lib.Config, store: Store, log=_stderr, force: bool = False):
    c = cfg.ingest
    want_actions = kind == "demos" or c.keep_actions
    # the default keys adapt to the dataset: an actionless one (our own `videos` export) ingests as videos with no
    # flag, one without state has no proprio; a key set by hand, or the actions of demos, must be there
    defaults = config_lib.IngestConfig()
    optional = {"state"} if c.state_key == defaults.state_key else set()
    if kind == "videos" and c.action_key == defaults.action_key:
        optional.add("action")
    ds = LeRobotDataset(path, c.camera, c.action_key if want_actions else "", c.state_key, optional=optional, log=log)
    info = {
        "format": "lerobot",
        "version": ds.version,
        "path": str(Path(path).resolve()),
        "fingerprint": fingerprint(path),
        "camera": ds.camera,
        "fps": ds.fps,
    }
    log(f"[ingest] LeRobot {ds.version} at {path}: {len(ds)} episodes, camera {ds.camera}, {ds.fps:g} fps")
    return ingest(ds.episodes(), kind=kind, cfg=cfg, store=store, source_info=info, code=CODE, log=log, force=force)


def ingest_videos(
    directory: str | Path, labels: str | Path, cfg: config_lib.Config, store: Store, log=_stderr, force: bool = False
):
    table = read_labels(labels, cfg.ingest.use_template)
    info = {
        "format": "videos",
        "path": str(Path(directory).resolve()),
        "labels": str(Path(labels).resolve()),
        "fingerprint": fingerprint(directory),
        "labelled_clips": len(table),
    }
    log(f"[ingest] {len(table)} labelled clips in {directory}")
    return ingest(
        clips(directory, table), kind="videos", cfg=cfg, store=store, source_info=info, code=CODE, log=log, force=force
    )


def ingest_mcap(path: str | Path, kind: str, cfg: config_lib.Config, store: Store, log=_stderr, force: bool = False):
    """A folder of MCAP episodes: each file validated (demos: `data.action_dim` numbers per action), then resampled
    to `data.fps` and resized to `data.image_size` like any other source (a no-op where they already match)."""
    paths = mcap_files(path)
    info = {
        "format": "mcap",
        "path": str(Path(path).resolve()),
        "fingerprint": fingerprint(path),
        "files": len(paths),
    }
    log(f"[ingest] {len(paths)} MCAP episode files in {path}")
    action_dim = cfg.data.action_dim if kind == "demos" else 0
    source = mcap_episodes(path, paths, action_dim)
    return ingest(source, kind=kind, cfg=cfg, store=store, source_info=info, code=CODE, log=log, force=force)


def main(argv: Sequence[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    parser = argparse.ArgumentParser(
        prog="vipra ingest", description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    sub = parser.add_subparsers(dest="source", required=True)
    p = sub.add_parser("lerobot", help="a LeRobot v2.1 or v3.0 dataset directory")
    p.add_argument("path")
    p.add_argument("--kind", choices=("videos", "demos"), default="videos")
    p = sub.add_parser("videos", help="a folder of video clips with an SSv2-style labels JSON")
    p.add_argument("path")
    p.add_argument("--labels", required=True, help="labels JSON: [{id, label, template}] or {id: label}")
    p = sub.add_parser("mcap", help="a folder of MCAP episode files (the project's format)")
    p.add_argument("path")
    p.add_argument("--kind", choices=("videos", "demos"), default="videos")
    for p in sub.choices.values():
        add_store_arg(p)
        p.add_argument("--force", action="store_true", help="rebuild even if the store holds this ingest")

    def body() -> int:
        cfg, rest = config_lib.parse_args(argv)
        args = parser.parse_args(rest)
        store = store_from_arg(args.store)
        if args.source == "lerobot":
            art = ingest_lerobot(args.path, args.kind, cfg, store, force=args.force)
        elif args.source == "mcap":
            art = ingest_mcap(args.path, args.kind, cfg, store, force=args.force)
        else:
            art = ingest_videos(args.path, args.labels, cfg, store, force=args.force)
        print(art.path)
        return 0

    return run_command(body, EpisodeError, IngestError)


if __name__ == "__main__":
    raise SystemExit(main())
