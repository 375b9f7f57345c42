"""Training and scoring windows as the policy heads read them: an `Observation` and its normalised `Actions`."""

from __future__ import annotations

import numpy as np

from vipra_jax.data.token_windows import TokenWindows
from vipra_jax.models.action_norm import ActionBins, ActionStats
from vipra_jax.models.batch import Actions, Observation


def chunk_batch(
    windows: TokenWindows, ids: np.ndarray, stats: ActionStats, bins: ActionBins | None, *, future: bool
) -> tuple[Observation, Actions]:
    """The windows `ids` as the policy reads them: normalised chunks, their bins where `bins` are given, and frame
    t+H (tokens, and pixels where the windows carry them) only where `future` (+SP3 predicts it)."""
    b = windows.gather(ids)
    chunk = stats.normalize(b.actions).astype(np.float32)
    tokens = None if bins is None else bins.encode(chunk).reshape(len(ids), -1).astype(np.int32)
    obs = b.obs if future else b.obs.replace(future=None, future_images=None)
    return obs, Actions(chunk, tokens)
