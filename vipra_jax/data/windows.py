"""Windowed samples over episodes, in pixels (docs/data_format.md, "Training windows").

A window at step t holds frames (t-1, t), the future frame t+H, the action chunk t..t+H-1 and the instruction
(and, once labelled, the latent action chunk). Frame t-1 is clamped to 0 and t+H to the last frame. Actions past
the episode end are padded with zero deltas and the last gripper value (the official `delta-eef` rule), and
`action_mask` marks the real ones. Shuffling is a pure function of (seed, epoch). Batches are `WindowBatch`es
of pixels and strings on the host (this module never imports jax: `to_device` does, for callers that train).
"""

from __future__ import annotations

import dataclasses
from collections.abc import Iterator, Sequence
from dataclasses import dataclass

import numpy as np
from jaxtyping import Bool, Float32, Int32, UInt8

from vipra_jax.data.episode import Episode, EpisodeError, require_same_frame_size

GRIPPER = -1  # index of the gripper dimension in a 7-D action


@dataclass(frozen=True)
class Window:
    frames: UInt8[np.ndarray, "2 H W 3"]
    future_frame: UInt8[np.ndarray, "H W 3"]
    actions: Float32[np.ndarray, "K A"] | None
    action_mask: Bool[np.ndarray, " K"]
    latents: Int32[np.ndarray, "K C"] | None
    instruction: str
    episode: int
    step: int


def pad_action_chunk(actions: Float32[np.ndarray, "T A"], t: int, horizon: int) -> tuple[np.ndarray, np.ndarray]:
    """actions[t : t+horizon], padded past the end with zero deltas + the episode's last gripper value."""
    n, dim = actions.shape
    chunk = np.zeros((horizon, dim), np.float32)
    valid = max(0, min(horizon, n - t))
    chunk[:valid] = actions[t : t + valid]
    chunk[valid:, GRIPPER] = actions[-1, GRIPPER]
    mask = np.arange(horizon) < valid
    return chunk, mask


class WindowedDataset:
    """Every (episode, t) of a list of episodes as a window of horizon H."""

    def __init__(self, episodes: Sequence[Episode], horizon: int, latents: Sequence[np.ndarray] | None = None):
        if horizon < 1:
            raise ValueError(f"horizon: expected >= 1, got {horizon}")
        require_same_frame_size(episodes, "dataset")
        has_actions = {ep.actions is not None for ep in episodes}
        if len(has_actions) > 1:
            raise EpisodeError("dataset: mixes episodes with and without actions; split them into two datasets")
        if latents is not None:
            if len(latents) != len(episodes):
                raise EpisodeError(f"dataset: latents: {len(latents)} arrays for {len(episodes)} episodes")
            for i, (lat, ep) in enumerate(zip(latents, episodes, strict=True)):
                if lat.ndim != 3 or lat.shape[:2] != (ep.num_steps, horizon):
                    raise EpisodeError(
                        f"dataset: latents[{i}]: expected [T={ep.num_steps}, H={horizon}, C], got {lat.shape}"
                    )
        self.episodes = list(episodes)
        self.horizon = horizon
        self.latents = None if latents is None else [np.asarray(x, np.int32) for x in latents]
        self.has_actions = has_actions.pop()
        lengths = np.array([ep.num_steps for ep in self.episodes])
        self.index = np.stack(
            [np.repeat(np.arange(len(lengths)), lengths), np.concatenate([np.arange(n) for n in lengths])], axis=1
        )

    def __len__(self) -> int:
        return len(self.index)

    def __getitem__(self, i: int) -> Window:
        e, t = (int(x) for x in self.index[i])
        ep = self.episodes[e]
        last = ep.num_steps - 1
        frames = ep.frames[[max(t - 1, 0), t]]
        future = ep.frames[min(t + self.horizon, last)]
        if ep.actions is not None:
            actions, mask = pad_action_chunk(ep.actions, t, self.horizon)
        else:
            actions, mask = None, np.arange(self.horizon) < (ep.num_steps - t)
        latents = None if self.latents is None else self.latents[e][t]
        return Window(frames, future, actions, mask, latents, ep.meta.instruction, e, t)

    def order(self, seed: int, epoch: int) -> np.ndarray:
        """The sample order of one epoch: a permutation fixed by (seed, epoch)."""
        return np.random.default_rng([seed, epoch]).permutation(len(self))

    def batches(self, batch_size: int, seed: int, epoch: int = 0, *, drop_last: bool = True) -> Iterator[WindowBatch]:
        """Shuffled batches of stacked windows."""
        order = self.order(seed, epoch)
        stop = len(order) - len(order) % batch_size if drop_last else len(order)
        for start in range(0, stop, batch_size):
            yield collate([self[int(i)] for i in order[start : start + batch_size]])


@dataclass(frozen=True)
class WindowBatch:
    """Windows stacked along a leading batch axis; `actions` (videos have none) and `latents` (before labelling)
    may be absent."""

    frames: UInt8[np.ndarray, "B 2 H W 3"]
    future_frame: UInt8[np.ndarray, "B H W 3"]
    action_mask: Bool[np.ndarray, "B K"]
    episode: Int32[np.ndarray, " B"]
    step: Int32[np.ndarray, " B"]
    instruction: tuple[str, ...]
    actions: Float32[np.ndarray, "B K A"] | None = None
    latents: Int32[np.ndarray, "B K C"] | None = None


def collate(windows: Sequence[Window]) -> WindowBatch:
    return WindowBatch(
        frames=np.stack([w.frames for w in windows]),
        future_frame=np.stack([w.future_frame for w in windows]),
        action_mask=np.stack([w.action_mask for w in windows]),
        episode=np.array([w.episode for w in windows], np.int32),
        step=np.array([w.step for w in windows], np.int32),
        instruction=tuple(w.instruction for w in windows),
        actions=None if windows[0].actions is None else np.stack([w.actions for w in windows]),
        latents=None if windows[0].latents is None else np.stack([w.latents for w in windows]),
    )


def to_device(batch: WindowBatch) -> WindowBatch:
    """The numeric arrays of a batch as jax arrays (the instructions stay host strings)."""
    import jax.numpy as jnp  # noqa: PLC0415 (jax is imported only by callers that train)

    arrays = {
        f.name: jnp.asarray(getattr(batch, f.name))
        for f in dataclasses.fields(batch)
        if f.name != "instruction" and getattr(batch, f.name) is not None
    }
    return dataclasses.replace(batch, **arrays)
