"""Fixed-length video clips over episodes, the latent action model's training unit, batched by step.

A clip is `frames` consecutive frames taken every `stride` steps (SSv2 stride 2, robot data 1, as official); an
episode shorter than one clip contributes none (counted in `skipped`). The batch of step k is a pure function of
(seed, k): sample g = k * batch + j is clip `perm(seed, epoch)[g mod N]` with epoch = g div N, so a resumed run reads
exactly the batches the uninterrupted run would have.
"""

from __future__ import annotations

import os
from collections.abc import Sequence
from pathlib import Path

import numpy as np
from jaxtyping import Float, UInt8

from vipra_jax.data.episode import Episode, EpisodeError, require_same_frame_size


def step_indices(n: int, step: int, batch_size: int, seed: int) -> np.ndarray:
    """Sample ids of training step `step`: sample g = step * batch + j is `perm(seed, epoch)[g mod n]`."""
    g = step * batch_size + np.arange(batch_size)
    epochs, pos = g // n, g % n
    out = np.empty(batch_size, np.int64)
    for epoch in np.unique(epochs):
        perm = np.random.default_rng([seed, int(epoch)]).permutation(n)
        sel = epochs == epoch
        out[sel] = perm[pos[sel]]
    return out


class ClipDataset:
    """Clips of episodes held in memory."""

    def __init__(self, episodes: Sequence[Episode], frames: int, stride: int = 1):
        self.image_hw = require_same_frame_size(episodes, "clips")
        self.episodes = list(episodes)
        self._build_index([ep.num_steps for ep in self.episodes], frames, stride)

    def _build_index(self, lengths: Sequence[int], frames: int, stride: int) -> None:
        if frames < 1:
            raise ValueError(f"clips: frames: expected >= 1, got {frames}")
        if stride < 1:
            raise ValueError(f"clips: stride: expected >= 1, got {stride}")
        self.frames, self.stride = frames, stride
        span = (frames - 1) * stride + 1
        starts = [(e, t) for e, n in enumerate(lengths) for t in range(n - span + 1)]
        self.num_episodes = len(lengths)
        self.skipped = sum(n < span for n in lengths)
        if not starts:
            raise EpisodeError(f"clips: no episode has the {span} steps one clip of {frames} frames needs")
        self.index = np.asarray(starts, np.int64)

    def __len__(self) -> int:
        return len(self.index)

    def clip(self, i: int) -> UInt8[np.ndarray, "T H W 3"]:
        e, t = self.index[i]
        return self.episodes[e].frames[t : t + (self.frames - 1) * self.stride + 1 : self.stride]

    def indices(self, step: int, batch_size: int, seed: int) -> np.ndarray:
        return step_indices(len(self), step, batch_size, seed)

    def batch(self, step: int, batch_size: int, seed: int) -> UInt8[np.ndarray, "B T H W 3"]:
        return np.stack([self.clip(int(i)) for i in self.indices(step, batch_size, seed)])


def gap_actions(actions: Float[np.ndarray, "N A"], starts: np.ndarray, stride: int) -> Float[np.ndarray, "S A"]:
    """The action of each transition from frame t to frame t + `stride`, for t in `starts`: the sum of the
    `stride` actions in between (the arm's commands are deltas, so their sum is the whole move), the last
    dimension, the gripper's absolute command, taken from the last of them (where the gripper is at frame t+k)."""
    steps = starts[:, None] + np.arange(stride)[None]  # [S, k]
    out = actions[steps].sum(1)
    out[:, -1] = actions[steps[:, -1], -1]
    return out.astype(np.float32)


class LabelledClips(ClipDataset):
    """Clips of episodes that record actions, with each clip's per-transition action (`gap_actions`)."""

    def __init__(self, episodes: Sequence[Episode], frames: int, stride: int = 1):
        missing = [i for i, ep in enumerate(episodes) if ep.actions is None]
        if missing:
            raise EpisodeError(f"labelled clips: episode {missing[0]} has no actions")
        super().__init__(episodes, frames, stride)

    def actions(self, i: int) -> Float[np.ndarray, "T1 A"]:
        e, t = self.index[i]
        starts = t + self.stride * np.arange(self.frames - 1)
        return gap_actions(self.episodes[e].actions, starts, self.stride)

    def all_actions(self) -> Float[np.ndarray, "N A"]:
        """Every clip transition's action, for the normalisation statistics."""
        return np.concatenate([self.actions(i) for i in range(len(self))])


def mixture_draws(
    sizes: Sequence[int], weights: np.ndarray, step: int, batch_size: int, seed: int, salt: int
) -> tuple[np.ndarray, np.ndarray]:
    """(source, item) of each sample of step `step`: source ~ weights, item uniform within it; from rng(seed, step)."""
    rng = np.random.default_rng([seed, step, salt])
    src = rng.choice(len(sizes), size=batch_size, p=weights)
    return src, np.array([rng.integers(sizes[s]) for s in src], np.int64)


def mixture_counts(sizes, weights, steps: int, batch_size: int, seed: int, salt: int) -> np.ndarray:
    """How many samples each source gives over `steps` training steps."""
    drawn = [mixture_draws(sizes, weights, k, batch_size, seed, salt)[0] for k in range(steps)]
    return np.bincount(np.concatenate(drawn), minlength=len(sizes))


class StreamingClips(ClipDataset):
    """The same clips, read from the episode files on demand: only the index (episode, start) and one batch of
    frames are in memory, whatever the corpus size. Batches equal `ClipDataset`'s for the same files."""

    def __init__(self, paths: Sequence[str | os.PathLike[str]], frames: int, stride: int = 1):
        from vipra_jax.data.mcap_io import read_episode_sizes  # noqa: PLC0415 (keeps mcap/cv2 out of plain imports)

        self.paths = [Path(p) for p in paths]
        if not self.paths:
            raise EpisodeError("clips: no episode files given")
        lengths, sizes = [], set()
        for p in self.paths:
            info = read_episode_sizes(p)
            lengths.append(info["num_steps"])
            sizes.add((info["image_height"], info["image_width"]))
        if len(sizes) > 1:
            raise EpisodeError(f"clips: episode files have different frame sizes {sorted(sizes)}")
        self.image_hw = sizes.pop()
        self._build_index(lengths, frames, stride)

    def clip(self, i: int) -> UInt8[np.ndarray, "T H W 3"]:
        from vipra_jax.data.mcap_io import read_frames  # noqa: PLC0415

        e, t = self.index[i]
        return read_frames(self.paths[e], np.arange(t, t + (self.frames - 1) * self.stride + 1, self.stride))


class Prefetcher:
    """`fn(step)` for the next `depth` steps computed on a background thread while step k is used.

    `fn` must be a pure function of the step (all batch functions here are), so prefetching changes nothing but
    the wait; asking for a step out of order just computes it.
    """

    def __init__(self, fn, depth: int = 2):
        from concurrent.futures import ThreadPoolExecutor  # noqa: PLC0415

        self.fn, self.depth = fn, depth
        self.pool = ThreadPoolExecutor(max_workers=1)
        self.pending: dict[int, object] = {}

    def __call__(self, step: int):
        fut = self.pending.pop(step, None)
        for k in list(self.pending):  # drop anything not ahead of this step
            if k < step or k > step + self.depth:
                self.pending.pop(k).cancel()
        for k in range(step + 1, step + 1 + self.depth):
            if k not in self.pending:
                self.pending[k] = self.pool.submit(self.fn, k)
        return fut.result() if fut is not None else self.fn(step)


class MixtureClips:
    """Clips from several sources, each sample's source drawn with the given weights (a weighted corpus).

    Sample j of step k: source s ~ weights, then a clip uniform within s, both from rng(seed, k): a pure function
    of (seed, step) like `ClipDataset.batch`, so resumed runs read the same batches.
    """

    def __init__(self, sources: Sequence[ClipDataset], weights: Sequence[float]):
        if len(sources) != len(weights) or not sources:
            raise ValueError(f"mixture: {len(sources)} sources for {len(weights)} weights")
        w = np.asarray(weights, np.float64)
        if (w < 0).any() or w.sum() <= 0:
            raise ValueError(f"mixture: weights must be >= 0 with a positive sum, got {list(weights)}")
        self.sources, self.weights = list(sources), w / w.sum()
        sizes = {s.image_hw for s in self.sources}
        if len(sizes) > 1:
            raise EpisodeError(f"mixture: sources have different frame sizes {sorted(sizes)}")

    def __len__(self) -> int:
        return sum(len(s) for s in self.sources)

    def draws(self, step: int, batch_size: int, seed: int) -> tuple[np.ndarray, np.ndarray]:
        return mixture_draws([len(s) for s in self.sources], self.weights, step, batch_size, seed, salt=11)

    def batch(self, step: int, batch_size: int, seed: int) -> UInt8[np.ndarray, "B T H W 3"]:
        src, clip = self.draws(step, batch_size, seed)
        return np.stack([self.sources[s].clip(int(c)) for s, c in zip(src, clip, strict=True)])

    def clip(self, i: int) -> UInt8[np.ndarray, "T H W 3"]:
        """Clip i of the sources laid end to end (for fixed evaluation sets)."""
        for s in self.sources:
            if i < len(s):
                return s.clip(i)
            i -= len(s)
        raise IndexError(i)

    def counts(self, steps: int, batch_size: int, seed: int) -> np.ndarray:
        return mixture_counts([len(s) for s in self.sources], self.weights, steps, batch_size, seed, salt=11)
