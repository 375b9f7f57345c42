"""The typed batches the models read, in place of dicts whose keys depend on the config.

- `Text`: the instruction, as BPE ids or frozen MiniLM features (whichever the model's `text_encoder` takes), with
  the validity mask of each position.
- `Observation`: the conditioning of every stage, text and frames t-1, t (their image tokens, or their pixels where
  the step tokenises them itself), plus frame t+H where a loss predicts it (pretraining's future frame, +SP3), and
  the proprio vector for a policy that reads it (the visuomotor baseline).
- `Actions`: a finetuning window's targets, the normalised action chunk and, for the binned head, its bins.
- `TokenBatch`: what `data.token_windows` gathers, an observation with the window's latent or raw action chunk.

Fields a config does not use are None (an empty pytree node), so jit, `jax.tree.map` and sharding see only the
arrays that exist. The leaves are numpy arrays on the host and jax arrays on device, the same classes. Specs (the
same structs with `jax.ShapeDtypeStruct` leaves) come from the models' shapes (`VideoModelShape.inputs_spec`,
`VideoActionHead.inputs_spec`); `fake` fills one with zeros, `check` compares a batch with one.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct
from jaxtyping import Array, Bool, Float, Int, UInt8


class BatchError(ValueError):
    """A batch that does not fit its spec or its fields; the message names the field."""


@struct.dataclass
class Text:
    valid: Bool[Array, "B L"]  # False: padding past the instruction's end
    ids: Int[Array, "B L"] | None = None  # BPE ids (text_encoder "bpe")
    features: Float[Array, "B L F"] | None = None  # frozen MiniLM features (text_encoder "minilm")

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> Text:
        """From `text_valid` and one of `text_ids` / `text_features` (the flat form)."""
        _require_known(d, ("text_valid", "text_ids", "text_features"), "text")
        if "text_valid" not in d:
            raise BatchError("text: no text_valid")
        if ("text_ids" in d) == ("text_features" in d):
            raise BatchError("text: expected exactly one of text_ids (BPE) or text_features (MiniLM)")
        return cls(d["text_valid"], d.get("text_ids"), d.get("text_features"))


@struct.dataclass
class Observation:
    text: Text
    frames: Int[Array, "B 2 N"] | None = None  # image tokens of frames t-1 and t
    future: Int[Array, "B N"] | None = None  # frame t+H's tokens: a training target, teacher-forced
    images: UInt8[Array, "B 2 H W 3"] | None = None  # pixels of frames t-1, t (tokenised inside the step)
    future_images: UInt8[Array, "B H W 3"] | None = None  # pixels of frame t+H (+SP3 with augmentation)
    # the robot's state at t (TCP xyz, quaternion, gripper); only a policy built to read it does (the baseline's
    # `finetune.visuomotor.proprio`), ViPRA's policies never
    proprio: Float[Array, "B P"] | None = None

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> Observation:
        """From the flat form: `text_valid`, `text_ids` or `text_features`, `frames` and/or `images`, optionally
        `future`, `future_images` and `proprio`."""
        fields = ("frames", "future", "images", "future_images", "proprio")
        _require_known(d, ("text_valid", "text_ids", "text_features", *fields), "observation")
        if "frames" not in d and "images" not in d:
            raise BatchError("observation: no frames (image tokens) and no images (pixels)")
        text = Text.from_dict({k: v for k, v in d.items() if k.startswith("text_")})
        return cls(text, *(d.get(k) for k in fields))

    @property
    def batch_size(self) -> int:
        return int(self.text.valid.shape[0])


@struct.dataclass
class Actions:
    chunk: Float[Array, "B K A"]  # actions t..t+K-1, normalised (z-score, the gripper raw)
    tokens: Int[Array, "B KA"] | None = None  # their per-dimension bins, row-major (the binned head's targets)


@struct.dataclass
class TokenBatch:
    obs: Observation
    latents: Int[Array, "B H C"] | None = None  # the latent action chunk (pretraining)
    actions: Float[Array, "B K A"] | None = None  # the raw action chunk (demos)
    action_mask: Bool[Array, "B K"] | None = None  # False: padding past the episode's end

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> TokenBatch:
        """From the flat form: the observation's keys plus `latents`, `actions`, `action_mask`."""
        own = ("latents", "actions", "action_mask")
        return cls(Observation.from_dict({k: v for k, v in d.items() if k not in own}), *(d.get(k) for k in own))


def _require_known(d: Mapping[str, Any], known: tuple[str, ...], what: str) -> None:
    unknown = sorted(set(d) - set(known))
    if unknown:
        raise BatchError(f"{what}: unknown field {unknown[0]!r}; expected some of {list(known)}")


def spec(shape: tuple[int, ...], dtype) -> jax.ShapeDtypeStruct:
    return jax.ShapeDtypeStruct(tuple(shape), jnp.dtype(dtype))


def fake(tree_spec):
    """Zeros of a spec (a batch struct with `jax.ShapeDtypeStruct` leaves): for shapes only (compiling, timing)."""
    return jax.tree.map(lambda s: jnp.zeros(s.shape, s.dtype), tree_spec)


def check(batch, tree_spec, what: str = "batch") -> None:
    """Raise `BatchError` naming the first field whose presence, shape or dtype differs from the spec."""
    got = dict(jax.tree_util.tree_flatten_with_path(batch)[0])
    want = dict(jax.tree_util.tree_flatten_with_path(tree_spec)[0])
    for path in sorted(set(got) | set(want), key=str):
        name = what + jax.tree_util.keystr(path)
        if path not in got:
            raise BatchError(f"{name}: missing")
        if path not in want:
            raise BatchError(f"{name}: not expected here")
        g, w = got[path], want[path]
        if tuple(np.shape(g)) != w.shape or jnp.dtype(g.dtype) != w.dtype:
            raise BatchError(
                f"{name}: expected {w.dtype} {list(w.shape)}, got {jnp.dtype(g.dtype)} {list(np.shape(g))}"
            )
