"""`Policy.act(obs) -> actions [B, H, 7]`: frames and instructions in, un-normalised action chunks out.

One object for evaluation, benchmarks and serving. The jitted function takes every weight as an argument (policy,
tokenizer) and does, on device: tokenise frames t-1 and t, run the prefix once, then the 10-step Euler integrator
over the prefix KV cache (FM) or greedy decoding of the action bins (AR), and un-normalise. Instructions become
text rows on the host, once per distinct instruction (MiniLM features or BPE ids).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field

import jax
import jax.numpy as jnp
import numpy as np
from flax import nnx
from jaxtyping import Float, UInt8

from vipra_jax.models.policy_model import PolicyModel
from vipra_jax.models.text import BPETokenizer, MiniLM
from vipra_jax.models.vq_tokenizer import VQTokenizer
from vipra_jax.policy import sampling
from vipra_jax.policy.normalize import ActionBins, ActionStats


@dataclass
class TextRows:
    """Instruction -> fixed-length text arrays for the prefix, cached per distinct instruction."""

    encoder: str
    length: int
    bpe: BPETokenizer | None = None
    _minilm: MiniLM | None = field(default=None, repr=False)
    _cache: dict[str, dict[str, np.ndarray]] = field(default_factory=dict, repr=False)

    def rows(self, texts: Sequence[str]) -> dict[str, np.ndarray]:
        missing = sorted(set(texts) - set(self._cache))
        if missing:
            if self.encoder == "bpe":
                ids, valid = self.bpe.encode(missing, self.length)
                new = {"text_ids": ids, "text_valid": valid}
            else:
                self._minilm = self._minilm or MiniLM()
                feats, valid = self._minilm.features(missing, self.length)
                new = {"text_features": feats, "text_valid": valid}
            for i, s in enumerate(missing):
                self._cache[s] = {k: v[i] for k, v in new.items()}
        keys = self._cache[texts[0]].keys()
        return {k: np.stack([self._cache[s][k] for s in texts]) for k in keys}


class Policy:
    def __init__(
        self,
        model: PolicyModel,
        tokenizer: VQTokenizer,
        stats: ActionStats,
        text: TextRows,
        *,
        bins: ActionBins | None = None,
        flow_steps: int = 10,
    ):
        if model.action.kind == "ar" and bins is None:
            raise ValueError("policy: an AR model needs its action bins")
        self.action = model.action
        self.stats, self.bins, self.text, self.flow_steps = stats, bins, text, flow_steps
        self.image_size = tokenizer.shape.image_size
        self._model = nnx.split(model)
        self._tokenizer = nnx.split(tokenizer)
        self._fn = jax.jit(self.chunk)

    @property
    def weights(self):
        """Everything `chunk` reads that is an array: pass it as a jit argument, never close over it."""
        return self._model[1], self._tokenizer[1]

    def text_rows(self, instructions: Sequence[str]) -> dict[str, np.ndarray]:
        """Text inputs of the prefix for each instruction (host side, cached per distinct instruction)."""
        return self.text.rows(list(instructions))

    def chunk(
        self,
        weights,
        frames: UInt8[jax.Array, "B 2 H W 3"],
        text: dict[str, jax.Array],
        noise: Float[jax.Array, "B H A"],
    ) -> Float[jax.Array, "B H A"]:
        """Pure and jittable: un-normalised action chunks for frames (t-1, t); `noise` is the FM starting point."""
        model_state, tok_state = weights
        model = nnx.merge(self._model[0], model_state)
        tok = nnx.merge(self._tokenizer[0], tok_state)
        b = frames.shape[0]
        x = frames.reshape(b * 2, *frames.shape[2:]).astype(jnp.float32) / 255.0
        tokens = tok.tokenize(x).reshape(b, 2, -1)
        batch = {"frames": tokens, **text}
        if self.action.kind == "fm":
            a = sampling.sample_fm(model, batch, noise, self.flow_steps)
        else:
            ids = sampling.decode_ar(model, batch).reshape(b, self.action.horizon, self.action.action_dim)
            a = self.bins.decode(ids)
        return self.stats.denormalize(a)

    def act(
        self, frames: UInt8[np.ndarray, "B 2 H W 3"], instructions: Sequence[str], seed: int | jax.Array = 0
    ) -> Float[np.ndarray, "B H A"]:
        """Action chunks for frames (t-1, t) and instructions; `seed` (or a key) draws the FM noise."""
        frames = np.asarray(frames)
        if frames.ndim != 5 or frames.shape[1] != 2 or frames.shape[2:] != (self.image_size, self.image_size, 3):
            raise ValueError(
                f"policy: frames: expected uint8 [B, 2, {self.image_size}, {self.image_size}, 3], got {frames.shape}"
            )
        if len(instructions) != len(frames):
            raise ValueError(f"policy: {len(instructions)} instructions for {len(frames)} frame pairs")
        key = jax.random.PRNGKey(seed) if isinstance(seed, int) else seed
        noise = jax.random.normal(key, (len(frames), self.action.horizon, self.action.action_dim))
        text = {k: jnp.asarray(v) for k, v in self.text_rows(instructions).items()}
        return np.asarray(self._fn(self.weights, jnp.asarray(frames), text, noise))
