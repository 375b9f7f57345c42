"""Action normalisation: per-dimension z-score over the training demos, the gripper left raw (the official code's
rule); and per-dimension quantile bins for the autoregressive variant."""

from __future__ import annotations

import json
from dataclasses import dataclass

import numpy as np
from jaxtyping import Float, Int

GRIPPER = -1
STD_FLOOR = 1e-6  # added to every std: a constant dimension normalises to 0, not 0/0


@dataclass(frozen=True)
class ActionStats:
    mean: tuple[float, ...]
    std: tuple[float, ...]

    @classmethod
    def fit(cls, actions: Float[np.ndarray, "N A"]) -> ActionStats:
        mean = actions.mean(0).astype(np.float64)
        std = actions.std(0).astype(np.float64) + STD_FLOOR
        mean[GRIPPER], std[GRIPPER] = 0.0, 1.0  # the gripper command (+1 open / -1 close) stays raw
        return cls(tuple(float(x) for x in mean), tuple(float(x) for x in std))

    def normalize(self, a: np.ndarray) -> np.ndarray:
        return (a - np.asarray(self.mean, np.float32)) / np.asarray(self.std, np.float32)

    def denormalize(self, a):
        """Works on numpy and jax arrays alike."""
        return a * np.asarray(self.std, np.float32) + np.asarray(self.mean, np.float32)

    def to_json(self) -> bytes:
        return json.dumps({"mean": self.mean, "std": self.std}, indent=1).encode()

    @classmethod
    def from_json(cls, text: str) -> ActionStats:
        d = json.loads(text)
        return cls(tuple(d["mean"]), tuple(d["std"]))


@dataclass(frozen=True)
class ActionBins:
    """`bins` quantile bins per dimension over normalised actions: edges [A, bins - 1], values [A, bins].

    A bin decodes to the mean of the training values that fell into it, not to the midpoint of its edges: with
    tied data (the gripper's +-1, a constant dimension, exact zeros) many quantile edges coincide and a midpoint
    can lie between two tied values (the gripper's -1 used to decode to 0, half open). A value that fills at least
    one bin on its own (its edge repeats) also gets a bin that holds exactly it, so it round-trips bit for bit.
    Bins that no training value fell into decode to the midpoint of their edges, clipped to the data's range.
    """

    edges: tuple[tuple[float, ...], ...]
    values: tuple[tuple[float, ...], ...]

    @classmethod
    def fit(cls, actions: Float[np.ndarray, "N A"], bins: int) -> ActionBins:
        if actions.ndim != 2 or len(actions) == 0:
            raise ValueError(f"action bins: expected actions [N, A] with N > 0, got shape {actions.shape}")
        if bins < 2:
            raise ValueError(f"action bins: expected bins >= 2, got {bins}")
        q = np.linspace(0, 1, bins + 1)
        edges, values = [], []
        for d in range(actions.shape[1]):
            x = actions[:, d].astype(np.float64)
            b = np.quantile(x, q)
            e = _isolate_ties(b[1:-1])
            tok = np.searchsorted(e, x, side="right")
            count = np.bincount(tok, minlength=bins)
            total = np.bincount(tok, weights=x, minlength=bins)
            lo, hi = np.concatenate([[b[0]], e]), np.concatenate([e, [b[-1]]])
            empty = np.clip((lo + hi) / 2, b[0], b[-1])
            v = np.where(count > 0, total / np.maximum(count, 1), empty)
            # the mean of equal values can round away from them; those bins hold one value, so take it
            same = count > 0
            v[same] = np.clip(v[same], _bin_min(tok, x, bins)[same], _bin_max(tok, x, bins)[same])
            edges.append(tuple(float(y) for y in e))
            values.append(tuple(float(y) for y in v))
        return cls(tuple(edges), tuple(values))

    @property
    def bins(self) -> int:
        return len(self.values[0])

    def encode(self, a: Float[np.ndarray, "... A"]) -> Int[np.ndarray, "... A"]:
        return np.stack([np.searchsorted(np.asarray(e), a[..., d], side="right") for d, e in enumerate(self.edges)], -1)

    def decode(self, tokens):
        """Bin values of tokens [..., A] (numpy or jax)."""
        c = np.asarray(self.values, np.float32)  # [A, bins]
        return c[np.arange(c.shape[0]), tokens] if isinstance(tokens, np.ndarray) else _take(c, tokens)

    def to_json(self) -> bytes:
        return json.dumps({"edges": self.edges, "values": self.values}).encode()

    @classmethod
    def from_json(cls, text: str) -> ActionBins:
        d = json.loads(text)
        if "values" not in d:
            raise ValueError(
                "bins.json: no 'values' field (bins decoded to edge midpoints, which cannot close the gripper); "
                "rebuild the finetune artifact"
            )
        return cls(tuple(map(tuple, d["edges"])), tuple(map(tuple, d["values"])))


def _isolate_ties(edges: np.ndarray) -> np.ndarray:
    """Quantile edges where each repeated value v gets the bin [v, next float after v), which holds only v."""
    e = edges.copy()
    last_of_run = np.flatnonzero((e[:-1] == e[1:]) & np.append(e[1:-1] != e[2:], True))
    e[last_of_run + 1] = np.nextafter(e[last_of_run + 1], np.inf)
    return np.maximum.accumulate(e)  # a raised edge must not pass the next one


def _bin_min(tok: np.ndarray, x: np.ndarray, bins: int) -> np.ndarray:
    out = np.full(bins, np.inf)
    np.minimum.at(out, tok, x)
    return out


def _bin_max(tok: np.ndarray, x: np.ndarray, bins: int) -> np.ndarray:
    out = np.full(bins, -np.inf)
    np.maximum.at(out, tok, x)
    return out


def _take(values: np.ndarray, tokens):
    import jax.numpy as jnp  # noqa: PLC0415

    c = jnp.asarray(values)
    return c[jnp.arange(c.shape[0]), tokens]
