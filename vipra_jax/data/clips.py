"""Fixed-length video clips over episodes, the latent action model's training unit, batched by step.

A clip is `frames` consecutive frames taken every `stride` steps (SSv2 stride 2, robot data 1, as official); an
episode shorter than one clip contributes none (counted in `skipped`). The batch of step k is a pure function of
(seed, k): sample g = k * batch + j is clip `perm(seed, epoch)[g mod N]` with epoch = g div N, so a resumed run reads
exactly the batches the uninterrupted run would have.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
from jaxtyping import UInt8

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
    def __init__(self, episodes: Sequence[Episode], frames: int, stride: int = 1):
        if frames < 1:
            raise ValueError(f"clips: frames: expected >= 1, got {frames}")
        if stride < 1:
            raise ValueError(f"clips: stride: expected >= 1, got {stride}")
        require_same_frame_size(episodes, "clips")
        self.episodes = list(episodes)
        self.frames, self.stride = frames, stride
        span = (frames - 1) * stride + 1
        starts = [(e, t) for e, ep in enumerate(self.episodes) for t in range(ep.num_steps - span + 1)]
        self.skipped = sum(ep.num_steps < span for ep in self.episodes)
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
        sizes = {s.episodes[0].image_hw for s in self.sources}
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
