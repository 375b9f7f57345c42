"""Training windows over tokenised episodes: image tokens of frames t-1, t, t+H, the latent chunk (pretraining) or
the action chunk (finetuning), the text.

Built from three artifacts' payloads: per-episode image tokens [T, N] (`image_tokens`), latent labels [T, H, C]
(`labels`) and each episode's instruction (the `videos` metadata). Frame t-1 is clamped to 0 and t+H to the last
frame, as `data.windows`. Text rows come from a table with one row per distinct instruction, so the frozen MiniLM
runs once per instruction, not once per sample. The batch of step k is a pure function of (seed, k), so a resumed
run reads the same batches. A batch is a `models.batch.TokenBatch` (numpy leaves).
"""

from __future__ import annotations

from collections.abc import Sequence

import jax
import numpy as np
from jaxtyping import Int32

from vipra_jax.data.clips import mixture_counts, mixture_draws, step_indices
from vipra_jax.data.episode import EpisodeError
from vipra_jax.data.windows import pad_action_chunk
from vipra_jax.models.batch import Observation, Text, TokenBatch


class TokenWindows:
    def __init__(
        self,
        tokens: Sequence[np.ndarray],
        labels: Sequence[np.ndarray] | None,
        instruction_ids: Sequence[int],
        horizon: int,
        text: Text,
        names: Sequence[str] | None = None,
        actions: Sequence[np.ndarray] | None = None,
        action_chunk: int | None = None,
        images: Sequence[np.ndarray] | None = None,
        future_images: bool = True,
    ):
        """`text`: one row per instruction id (BPE ids or MiniLM features, and the validity mask);
        `actions`: per episode [T, A] (demos), giving each window its padded chunk t..t+K-1, K = `action_chunk`
        (default: the horizon H); `images`: per episode uint8 [T, H, W, 3] frames, giving each window the pixels of
        frames t-1, t (`images`) and, with `future_images`, t+H (`future_images`) as well, for augmentation before
        tokenising (pretraining's pixel tokens read frames t-1, t only)."""
        names = list(names or [f"episode {i}" for i in range(len(tokens))])
        if labels is not None and len(labels) != len(tokens):
            raise EpisodeError(f"token windows: {len(labels)} label arrays for {len(tokens)} token arrays")
        if len(instruction_ids) != len(tokens):
            raise EpisodeError(f"token windows: {len(instruction_ids)} instructions for {len(tokens)} episodes")
        for i, tok in enumerate(tokens):
            if tok.ndim != 2 or tok.shape[1] != tokens[0].shape[1]:
                raise EpisodeError(
                    f"token windows: {names[i]}: image tokens {tok.shape}, expected [T, {tokens[0].shape[1]}]"
                )
            if labels is not None and (labels[i].ndim != 3 or labels[i].shape[:2] != (len(tok), horizon)):
                raise EpisodeError(
                    f"token windows: {names[i]}: latent labels {labels[i].shape}, "
                    f"expected [T={len(tok)}, H={horizon}, C]"
                )
        if actions is not None:
            for i, (act, tok) in enumerate(zip(actions, tokens, strict=True)):
                if act.ndim != 2 or len(act) != len(tok):
                    raise EpisodeError(f"token windows: {names[i]}: actions {act.shape}, expected [T={len(tok)}, A]")
        if images is not None:
            for i, (img, tok) in enumerate(zip(images, tokens, strict=True)):
                if img.ndim != 4 or len(img) != len(tok) or img.dtype != np.uint8:
                    got = f"{img.dtype} {img.shape}"
                    raise EpisodeError(
                        f"token windows: {names[i]}: frames {got}, expected uint8 [T={len(tok)}, H, W, 3]"
                    )
        self.images = None if images is None else list(images)
        self.future_images = future_images
        self.names = names
        self.actions = None if actions is None else [np.asarray(a, np.float32) for a in actions]
        self.tokens = [np.asarray(t, np.int32) for t in tokens]
        self.labels = None if labels is None else [np.asarray(x, np.int32) for x in labels]
        self.instruction_ids = np.asarray(instruction_ids, np.int32)
        self.horizon = horizon
        self.action_chunk = horizon if action_chunk is None else action_chunk
        self.text = jax.tree.map(np.asarray, text)
        lengths = np.array([len(t) for t in self.tokens])
        self.index = np.stack(
            [np.repeat(np.arange(len(lengths)), lengths), np.concatenate([np.arange(n) for n in lengths])], axis=1
        )

    def __len__(self) -> int:
        return len(self.index)

    def gather(self, ids: np.ndarray) -> TokenBatch:
        e, t = self.index[ids, 0], self.index[ids, 1]
        frames = np.empty((len(ids), 2, self.tokens[0].shape[1]), np.int32)
        future = np.empty((len(ids), self.tokens[0].shape[1]), np.int32)
        for j, (ei, ti) in enumerate(zip(e, t, strict=True)):
            tok = self.tokens[ei]
            frames[j, 0], frames[j, 1] = tok[max(ti - 1, 0)], tok[ti]
            future[j] = tok[min(ti + self.horizon, len(tok) - 1)]
        images = future_images = latents = actions = mask = None
        if self.images is not None:
            prev = [self.images[ei][max(ti - 1, 0)] for ei, ti in zip(e, t, strict=True)]
            cur = [self.images[ei][ti] for ei, ti in zip(e, t, strict=True)]
            images = np.stack([np.stack(prev), np.stack(cur)], axis=1)
            if self.future_images:
                future_images = np.stack(
                    [
                        self.images[ei][min(ti + self.horizon, len(self.images[ei]) - 1)]
                        for ei, ti in zip(e, t, strict=True)
                    ]
                )
        if self.labels is not None:
            latents = np.stack([self.labels[ei][ti] for ei, ti in zip(e, t, strict=True)])
        if self.actions is not None:
            chunks = [pad_action_chunk(self.actions[ei], ti, self.action_chunk) for ei, ti in zip(e, t, strict=True)]
            actions = np.stack([c for c, _ in chunks])
            mask = np.stack([m for _, m in chunks])
        rows = self.instruction_ids[e]
        text = jax.tree.map(lambda v: v[rows], self.text)
        obs = Observation(text, frames, future, images, future_images)
        return TokenBatch(obs, latents, actions, mask)

    def batch(self, step: int, batch_size: int, seed: int) -> TokenBatch:
        return self.gather(step_indices(len(self), step, batch_size, seed))


def instruction_table(instructions: Sequence[str]) -> tuple[list[str], Int32[np.ndarray, " E"]]:
    """Distinct instructions (sorted) and each episode's row in that list."""
    table = sorted(set(instructions))
    row = {s: i for i, s in enumerate(table)}
    return table, np.array([row[s] for s in instructions], np.int32)


class MixtureWindows:
    """Windows from several sources, each sample's source drawn with the given weights (a weighted corpus).

    Sample j of step k: source s ~ weights, then a window uniform within s, both from rng(seed, k).
    """

    def __init__(self, sources: Sequence[TokenWindows], weights: Sequence[float]):
        w = np.asarray(weights, np.float64)
        if len(sources) != len(w) or not sources or (w < 0).any() or w.sum() <= 0:
            raise EpisodeError(
                f"mixture: {len(sources)} sources with weights {list(weights)}: expected one >= 0 "
                "weight per source, with a positive sum"
            )
        self.sources, self.weights = list(sources), w / w.sum()

    def __len__(self) -> int:
        return sum(len(s) for s in self.sources)

    def draws(self, step: int, batch_size: int, seed: int) -> tuple[np.ndarray, np.ndarray]:
        return mixture_draws([len(s) for s in self.sources], self.weights, step, batch_size, seed, salt=23)

    def batch(self, step: int, batch_size: int, seed: int) -> TokenBatch:
        src, ids = self.draws(step, batch_size, seed)
        parts = {s: self.sources[s].gather(ids[src == s]) for s in np.unique(src)}
        first, treedef = jax.tree.flatten(parts[src[0]])
        out = [np.empty((batch_size, *x.shape[1:]), x.dtype) for x in first]
        for s, part in parts.items():
            for o, x in zip(out, jax.tree.leaves(part), strict=True):
                o[src == s] = x
        return jax.tree.unflatten(treedef, out)

    def counts(self, steps: int, batch_size: int, seed: int) -> np.ndarray:
        return mixture_counts([len(s) for s in self.sources], self.weights, steps, batch_size, seed, salt=23)
