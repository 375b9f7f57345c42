"""`Policy.act(obs) -> actions [B, H, 7]`: frames and instructions in, un-normalised action chunks out.

One object for evaluation, benchmarks and serving. The jitted function takes every weight as an argument (policy,
tokenizer) and does, on device: tokenise frames t-1 and t, then the model's `sample_actions` (the prefix once, then
the 10-step Euler integrator over its KV cache for FM, greedy decoding of the action bins for AR), and un-normalise.
A token policy built with `finetune.model.pixel_encoder resnet` gets the frames beside their tokens. A pixel policy
(the visuomotor baseline, models/visuomotor_head.py) has no tokenizer: its `sample_actions` reads the frames themselves
and, where it was built to, the proprio vector. Instructions become text rows on the host, once per distinct
instruction (MiniLM features or BPE ids).

Per call the host does as little as it can, since a small policy's chunk is a few ms on a GPU (docs/serving.md,
"Where the time goes"): the weights are flattened to a list once at load (flattening the nnx state on every call
cost more than the dispatch itself), the frames, key and proprio go into the one jitted call as numpy arrays (its
C++ path copies them to the device; a separate `jnp.asarray` per array costs more), the key of an int seed is
built on the host, and text rows are kept on the device per batch of instructions.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field

import jax
import jax.numpy as jnp
import numpy as np
from flax import nnx
from jaxtyping import Array, Float, UInt8, UInt32

from vipra_jax.models.action_norm import ActionStats
from vipra_jax.models.batch import Observation, Text
from vipra_jax.models.text import BPETokenizer, MiniLM, text_rows
from vipra_jax.models.video_action_head import VideoActionHead
from vipra_jax.models.visuomotor_head import VisuomotorHead
from vipra_jax.models.vq_tokenizer import VQTokenizer

# batches of instructions whose device text rows are kept: a lone robot repeats its instruction; bounded because a
# batch of 64 MiniLM rows is 64 x text_len x 384 floats (2.4 MB at 24 positions)
TEXT_CACHE = 64


def seed_key(seed: int) -> UInt32[np.ndarray, "2"]:
    """`jax.random.PRNGKey(seed)`'s data built on the host (no device op) for the default threefry key and
    0 <= seed < 2**32, where the key is [0, seed]; any other seed goes through JAX."""
    if jax.config.jax_default_prng_impl == "threefry2x32" and 0 <= seed < 2**32:
        return np.array([0, seed], np.uint32)
    return np.asarray(jax.random.PRNGKey(seed))


@dataclass
class TextRows:
    """Instruction -> fixed-length text arrays for the prefix, cached per distinct instruction."""

    encoder: str
    length: int
    bpe: BPETokenizer | None = None
    _minilm: MiniLM | None = field(default=None, repr=False)
    _cache: dict[str, Text] = field(default_factory=dict, repr=False)

    def rows(self, texts: Sequence[str]) -> Text:
        missing = sorted(set(texts) - set(self._cache))
        if missing:
            if self.encoder != "bpe":
                self._minilm = self._minilm or MiniLM()
            new = text_rows(self.encoder, self.length, missing, self.bpe, self._minilm)
            for i, s in enumerate(missing):
                self._cache[s] = jax.tree.map(lambda v, i=i: v[i], new)
        return jax.tree.map(lambda *rows: np.stack(rows), *(self._cache[s] for s in texts))


class Policy:
    """`tokenizer`: the frozen image tokenizer of a token policy (ViPRA, Scratch), None for a pixel policy, which
    then names the `image_size` it was trained on."""

    def __init__(
        self,
        model: VideoActionHead | VisuomotorHead,
        tokenizer: VQTokenizer | None,
        stats: ActionStats,
        text: TextRows,
        image_size: int | None = None,
    ):
        if (tokenizer is None) == (image_size is None):
            raise ValueError("policy: give a tokenizer (token policy) or an image_size (pixel policy), not both")
        self.model = model
        self.action = model.action
        self.stats, self.text = stats, text
        self.image_size = tokenizer.shape.image_size if tokenizer is not None else image_size
        self.reads_proprio = bool(getattr(model, "reads_proprio", False))
        self._model = nnx.split(model)
        self._tokenizer = nnx.split(tokenizer) if tokenizer is not None else None
        # flattened once: the jitted call's C++ path then reads a list of arrays, no nnx state, per call
        self._leaves, treedef = jax.tree.flatten(self.weights)
        self._fn = jax.jit(lambda leaves, obs, key: self.chunk(jax.tree.unflatten(treedef, leaves), obs, key))
        self._device_text: dict[tuple[str, ...], Text] = {}

    @property
    def weights(self):
        """Everything `chunk` reads that is an array: pass it as a jit argument, never close over it."""
        return self._model[1], (self._tokenizer[1] if self._tokenizer is not None else None)

    def text_rows(self, instructions: Sequence[str]) -> Text:
        """Text inputs of the prefix for each instruction (host side, cached per distinct instruction)."""
        return self.text.rows(list(instructions))

    def device_text_rows(self, instructions: Sequence[str]) -> Text:
        """`text_rows` on the device, kept per batch of instructions (at most `TEXT_CACHE` batches)."""
        key = tuple(instructions)
        if key not in self._device_text:
            if len(self._device_text) >= TEXT_CACHE:
                self._device_text.clear()
            self._device_text[key] = jax.device_put(self.text_rows(key))
        return self._device_text[key]

    def jitted_chunk(self, obs: Observation, key: UInt32[np.ndarray, "*B 2"]) -> Float[Array, "B H A"]:
        """`chunk` over the weights flattened at load, jitted: one compiled call per batch shape, which `act` and the
        server make; `obs` and `key` may be numpy arrays (copied to the device by the call)."""
        return self._fn(self._leaves, obs, key)

    def chunk(self, weights, obs: Observation, rng: Array) -> Float[Array, "B H A"]:
        """Pure and jittable: un-normalised action chunks for an observation of pixels (`obs.images`, frames t-1, t;
        and `obs.proprio` for a policy that reads it); `rng` is one key, or one per example
        (`VideoActionHead.sample_actions`)."""
        model_state, tok_state = weights
        model = nnx.merge(self._model[0], model_state)
        if self._tokenizer is None:  # a pixel policy reads the frames itself
            return self.stats.denormalize(model.sample_actions(rng, obs))
        tok = nnx.merge(self._tokenizer[0], tok_state)
        images = obs.images
        b = images.shape[0]
        x = images.reshape(b * 2, *images.shape[2:]).astype(jnp.float32) / 255.0
        tokens = tok.tokenize(x).reshape(b, 2, -1)
        # a token policy with a pixel encoder reads the frames beside their tokens
        a = model.sample_actions(rng, obs.replace(frames=tokens, images=images if model.reads_pixels else None))
        return self.stats.denormalize(a)

    def act(
        self,
        frames: UInt8[np.ndarray, "B 2 H W 3"],
        instructions: Sequence[str],
        seed: int | jax.Array | np.ndarray = 0,
        proprio: Float[np.ndarray, "B P"] | None = None,
    ) -> Float[np.ndarray, "B H A"]:
        """Action chunks for frames (t-1, t) and instructions; `seed` (or a key) draws the FM noise; `proprio` [B, 8]
        is read only by a policy built to read it (and required by one)."""
        frames = np.asarray(frames)
        want = f"uint8 [B, 2, {self.image_size}, {self.image_size}, 3]"
        if frames.ndim != 5 or frames.shape[1] != 2 or frames.shape[2:] != (self.image_size, self.image_size, 3):
            raise ValueError(f"policy: frames: expected {want}, got {frames.shape}")
        if frames.dtype != np.uint8:  # floats in [0, 1], 0..255 floats, NaN or bools would all be read as pixels
            raise ValueError(f"policy: frames: expected {want} (pixel values 0..255), got dtype {frames.dtype}")
        if len(frames) == 0:
            raise ValueError("policy: frames: an empty batch (B = 0); expected at least one frame pair")
        if isinstance(instructions, str) or not all(isinstance(s, str) for s in instructions):
            raise ValueError(
                f"policy: instructions: expected a sequence of B strings, got {type(instructions).__name__}"
                + ("" if isinstance(instructions, str) else " with non-strings in it")
            )
        if len(instructions) != len(frames):
            raise ValueError(f"policy: {len(instructions)} instructions for {len(frames)} frame pairs")
        state = None
        if self.reads_proprio:
            state = np.asarray(proprio, np.float32) if proprio is not None else None
            if state is None or state.shape != (len(frames), 8) or not np.isfinite(state).all():
                got = "none" if proprio is None else f"{np.asarray(proprio).dtype} {np.shape(proprio)}"
                want = f"finite float [{len(frames)}, 8]"
                raise ValueError(f"policy: proprio: this policy reads it; expected {want}, got {got}")
        key = seed_key(int(seed)) if isinstance(seed, int | np.integer) else seed
        obs = Observation(self.device_text_rows(instructions), images=frames, proprio=state)
        return np.asarray(self.jitted_chunk(obs, key))
