"""Finetuning windows over raw demo frames, for policies that read pixels (the visuomotor baseline): frames t-1 and
t, the instruction's text row, the proprio at t and the action chunk t..t+K-1.

The same windows `data.token_windows` cuts from the same demos (one per step, frame t-1 clamped to 0, the chunk
padded past the end by `data.windows.pad_action_chunk`), without image tokens. `gather(ids)` is a pure function of
the ids, so a training batch is a pure function of (seed, step) (`data.clips.step_indices`).
"""

from __future__ import annotations

from collections.abc import Sequence

import jax
import numpy as np
from jaxtyping import Float, UInt8

from vipra_jax.data.episode import EpisodeError
from vipra_jax.data.windows import pad_action_chunk
from vipra_jax.models.batch import Observation, Text


class PixelWindows:
    def __init__(
        self,
        frames: Sequence[UInt8[np.ndarray, "T H W 3"]],
        actions: Sequence[Float[np.ndarray, "T A"]],
        instruction_ids: Sequence[int],
        text: Text,
        action_chunk: int,
        proprio: Sequence[Float[np.ndarray, "T P"]] | None = None,
        names: Sequence[str] | None = None,
    ):
        """`text`: one row per instruction id; `proprio`: per episode [T, P], or None (the policy reads none)."""
        names = list(names or [f"episode {i}" for i in range(len(frames))])
        if not (len(frames) == len(actions) == len(instruction_ids) == len(names)):
            raise EpisodeError(
                f"pixel windows: {len(frames)} frame arrays, {len(actions)} action arrays, "
                f"{len(instruction_ids)} instructions, {len(names)} names"
            )
        for i, (img, act) in enumerate(zip(frames, actions, strict=True)):
            if img.ndim != 4 or img.dtype != np.uint8 or img.shape[1:] != frames[0].shape[1:]:
                raise EpisodeError(
                    f"pixel windows: {names[i]}: frames {img.dtype} {img.shape}, expected uint8 "
                    f"[T, {', '.join(map(str, frames[0].shape[1:]))}]"
                )
            if act.ndim != 2 or len(act) != len(img):
                raise EpisodeError(f"pixel windows: {names[i]}: actions {act.shape}, expected [T={len(img)}, A]")
            if proprio is not None and (proprio[i] is None or len(proprio[i]) != len(img)):
                got = None if proprio[i] is None else proprio[i].shape
                raise EpisodeError(f"pixel windows: {names[i]}: proprio {got}, expected [T={len(img)}, P]")
        self.frames = list(frames)
        self.actions = [np.asarray(a, np.float32) for a in actions]
        self.proprio = None if proprio is None else [np.asarray(p, np.float32) for p in proprio]
        self.instruction_ids = np.asarray(instruction_ids, np.int32)
        self.text = jax.tree.map(np.asarray, text)
        self.action_chunk = action_chunk
        self.names = names
        lengths = np.array([len(f) for f in self.frames])
        self.index = np.stack(
            [np.repeat(np.arange(len(lengths)), lengths), np.concatenate([np.arange(n) for n in lengths])], axis=1
        )

    def __len__(self) -> int:
        return len(self.index)

    def gather(self, ids: np.ndarray) -> tuple[Observation, Float[np.ndarray, "B K A"]]:
        """(observation of pixels, text rows and proprio where kept; raw action chunks) of windows `ids`."""
        e, t = self.index[ids, 0], self.index[ids, 1]
        pairs = zip(e, t, strict=True)
        images = np.stack([np.stack([self.frames[ei][max(ti - 1, 0)], self.frames[ei][ti]]) for ei, ti in pairs])
        chunks = np.stack(
            [pad_action_chunk(self.actions[ei], ti, self.action_chunk)[0] for ei, ti in zip(e, t, strict=True)]
        )
        proprio = None
        if self.proprio is not None:
            proprio = np.stack([self.proprio[ei][ti] for ei, ti in zip(e, t, strict=True)])
        text = jax.tree.map(lambda v: v[self.instruction_ids[e]], self.text)
        return Observation(text, images=images, proprio=proprio), chunks
