"""Episodes on disk (MCAP) and the windowed datasets built over them."""

from vipra_jax.data.episode import Episode, EpisodeError, EpisodeMeta
from vipra_jax.data.mcap_io import (
    encode_episode,
    episode_paths,
    read_episode,
    read_episode_meta,
    read_episodes,
    validate_episode,
    write_episode,
    write_episodes,
)
from vipra_jax.data.windows import Window, WindowBatch, WindowedDataset, collate, pad_action_chunk, to_device

__all__ = [
    "Episode",
    "EpisodeError",
    "EpisodeMeta",
    "Window",
    "WindowBatch",
    "WindowedDataset",
    "collate",
    "encode_episode",
    "episode_paths",
    "pad_action_chunk",
    "read_episode",
    "read_episode_meta",
    "read_episodes",
    "to_device",
    "validate_episode",
    "write_episode",
    "write_episodes",
]
