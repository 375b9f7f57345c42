"""A folder of MCAP episode files (the project's own format, e.g. written with the Foxglove SDK) as an ingest source.

Each file is validated as `vipra episodes validate` does it (schema, square frames, channels agreeing in time;
demos: `data.action_dim` numbers per action) and handed on with its own task, instruction, camera, embodiment and
success; a file that fails is yielded as its `IngestError`, so the ingest skips or refuses it like any other source.
"""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path

from vipra_jax.data.episode import EpisodeError
from vipra_jax.data.lerobot import SourceEpisode
from vipra_jax.data.mcap_io import episode_paths, validate_episode
from vipra_jax.data.video_io import IngestError


def mcap_files(directory: str | Path) -> list[Path]:
    """The episode files (`*.mcap`, any depth) of a directory, in a stable order; refused if there are none."""
    directory = Path(directory)
    if not directory.is_dir():
        what = "no such directory" if not directory.exists() else "not a directory"
        raise IngestError(f"{directory}: {what}; expected a directory of MCAP episode files (*.mcap)")
    try:
        paths = episode_paths(directory)
    except OSError as e:
        raise IngestError(f"{directory}: cannot be listed ({e.strerror})") from None
    if not paths:
        raise IngestError(f"{directory}: no episode files (*.mcap) in it")
    return paths


def mcap_episodes(directory: str | Path, paths: list[Path], action_dim: int) -> Iterator[SourceEpisode | IngestError]:
    """Each file of `paths` as a `SourceEpisode` named by its path under `directory`, or the reason it is not one."""
    directory = Path(directory)
    for p in paths:
        name = p.relative_to(directory).as_posix()
        try:
            ep = validate_episode(p, action_dim=action_dim)
        except EpisodeError as e:
            yield IngestError(str(e))
            continue
        except OSError as e:
            yield IngestError(f"{p}: cannot be read ({e.strerror})")
            continue
        m = ep.meta
        yield SourceEpisode(
            name=name,
            frames=ep.frames,
            actions=ep.actions,
            state=ep.proprio,
            instruction=m.instruction,
            fps=m.fps,
            camera=m.camera,
            embodiment=m.embodiment,
            success=m.success,
            task=m.task,
        )
