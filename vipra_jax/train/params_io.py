"""Model weights as `.npz` payloads (flat `a/b/c` keys): deterministic bytes, so artifact hashes repeat."""

from __future__ import annotations

import io
from collections.abc import Callable
from pathlib import Path
from typing import TypeVar

import jax
import numpy as np
from flax import nnx

M = TypeVar("M", bound=nnx.Module)


def _leaves(tree, prefix=""):
    for k, v in tree.items():
        key = f"{prefix}{k}"
        if isinstance(v, dict):
            yield from _leaves(v, key + "/")
        else:
            yield key, v


def _flatten(tree):
    for key, v in _leaves(tree):
        yield key, np.asarray(jax.device_get(v))


def state_to_npz(state: nnx.State) -> bytes:
    """Bytes of an .npz holding every array of `state` (np.savez stamps no times: same arrays, same bytes)."""
    buf = io.BytesIO()
    np.savez(buf, **dict(sorted(_flatten(nnx.to_pure_dict(state)))))
    return buf.getvalue()


def _load_npz_into(model: nnx.Module, path: str | Path) -> None:
    """Overwrite every variable of `model` from an .npz written by `state_to_npz`."""
    path = Path(path)
    state = nnx.state(model)
    pure = nnx.to_pure_dict(state)
    with np.load(path) as z:
        arrays = {k: z[k] for k in z.files}
    expected = dict(_leaves(pure))  # arrays, or shapes of an abstract model
    missing = sorted(set(expected) - set(arrays))
    if missing:
        raise ValueError(f"{path}: lacks {len(missing)} arrays the model needs, e.g. {missing[0]!r}")
    for key, ref in expected.items():
        if arrays[key].shape != ref.shape:
            raise ValueError(f"{path}: {key} has shape {arrays[key].shape}, the model needs {ref.shape}")

    def fill(tree, prefix=""):
        return {
            k: fill(v, f"{prefix}{k}/") if isinstance(v, dict) else jax.numpy.asarray(arrays[f"{prefix}{k}"])
            for k, v in tree.items()
        }

    nnx.replace_by_pure_dict(state, fill(pure))
    nnx.update(model, state)


def load_npz_model(make: Callable[[], M], path: str | Path) -> M:
    """The module `make()` builds, holding the .npz's arrays: shaped with `nnx.eval_shape`, so nothing is initialised
    at random first (no initialiser runs or compiles, no second copy of the weights in memory), then filled."""
    model = nnx.eval_shape(make)
    _load_npz_into(model, path)
    return model
