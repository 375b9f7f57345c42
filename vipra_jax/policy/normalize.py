"""Action normalisation: per-dimension z-score over the training demos, the gripper left raw (the official rule,
reference/anchors.md §1.8); and per-dimension quantile bins for the autoregressive variant."""

from __future__ import annotations

import json
from dataclasses import dataclass

import numpy as np
from jaxtyping import Float, Int

GRIPPER = -1


@dataclass(frozen=True)
class ActionStats:
    mean: tuple[float, ...]
    std: tuple[float, ...]

    @classmethod
    def fit(cls, actions: Float[np.ndarray, "N A"]) -> ActionStats:
        mean = actions.mean(0).astype(np.float64)
        std = actions.std(0).astype(np.float64) + 1e-6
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
    """`bins` quantile bins per dimension over normalised actions: edges [A, bins - 1], centres [A, bins]."""

    edges: tuple[tuple[float, ...], ...]
    centres: tuple[tuple[float, ...], ...]

    @classmethod
    def fit(cls, actions: Float[np.ndarray, "N A"], bins: int) -> ActionBins:
        q = np.linspace(0, 1, bins + 1)
        edges, centres = [], []
        for d in range(actions.shape[1]):
            b = np.quantile(actions[:, d].astype(np.float64), q)
            edges.append(tuple(float(x) for x in b[1:-1]))
            centres.append(tuple(float(x) for x in (b[:-1] + b[1:]) / 2))
        return cls(tuple(edges), tuple(centres))

    @property
    def bins(self) -> int:
        return len(self.centres[0])

    def encode(self, a: Float[np.ndarray, "... A"]) -> Int[np.ndarray, "... A"]:
        return np.stack([np.searchsorted(np.asarray(e), a[..., d], side="right") for d, e in enumerate(self.edges)], -1)

    def decode(self, tokens):
        """Bin centres of tokens [..., A] (numpy or jax)."""
        c = np.asarray(self.centres, np.float32)  # [A, bins]
        return c[np.arange(c.shape[0]), tokens] if isinstance(tokens, np.ndarray) else _take(c, tokens)

    def to_json(self) -> bytes:
        return json.dumps({"edges": self.edges, "centres": self.centres}).encode()

    @classmethod
    def from_json(cls, text: str) -> ActionBins:
        d = json.loads(text)
        return cls(tuple(map(tuple, d["edges"])), tuple(map(tuple, d["centres"])))


def _take(centres: np.ndarray, tokens):
    import jax.numpy as jnp  # noqa: PLC0415

    c = jnp.asarray(centres)
    return c[jnp.arange(c.shape[0]), tokens]
