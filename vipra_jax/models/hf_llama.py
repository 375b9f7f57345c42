"""Load a Hugging Face LLaMA checkpoint (safetensors, single file or sharded with an index json) into `Transformer`.

HF layout: `model.layers.N.self_attn.{q,k,v,o}_proj.weight` [out, in], `model.layers.N.mlp.{gate,up,down}_proj.weight`,
`model.layers.N.{input,post_attention}_layernorm.weight`, `model.norm.weight`, `model.embed_tokens.weight` [V, D],
`lm_head.weight` [V, D]. HF's rotate-half RoPE is the convention `transformer.rope` uses, so q/k need no permutation;
linear weights are transposed to [in, out] and stacked over layers. `config.json`, when present, must agree with
the model's shape (names the first field that differs). Tensors are read one at a time (memory-mapped), so a
7B checkpoint never has to be held twice.
"""

from __future__ import annotations

import json
from pathlib import Path

import jax.numpy as jnp
import numpy as np

from vipra_jax.models.transformer import Transformer

INDEX = "model.safetensors.index.json"
SINGLE = "model.safetensors"
_LINEAR = {
    "q_proj": "self_attn.q_proj",
    "k_proj": "self_attn.k_proj",
    "v_proj": "self_attn.v_proj",
    "o_proj": "self_attn.o_proj",
    "gate_proj": "mlp.gate_proj",
    "up_proj": "mlp.up_proj",
    "down_proj": "mlp.down_proj",
}
_NORMS = {"attn_norm": "input_layernorm", "mlp_norm": "post_attention_layernorm"}


class CheckpointFormatError(ValueError):
    """A checkpoint that is not in the expected layout; the message names the file and key."""


def _weight_map(path: Path) -> dict[str, Path]:
    if path.is_file():
        from safetensors import safe_open  # noqa: PLC0415

        with safe_open(str(path), "np") as f:
            return {k: path for k in f.keys()}  # noqa: SIM118 (safe_open is not a mapping)
    index = path / INDEX
    if index.exists():
        try:
            weight_map = json.loads(index.read_text())["weight_map"]
        except (json.JSONDecodeError, KeyError, TypeError) as e:
            raise CheckpointFormatError(f"{index}: expected JSON with a 'weight_map' object ({e})") from None
        return {k: path / v for k, v in weight_map.items()}
    if (path / SINGLE).exists():
        return _weight_map(path / SINGLE)
    raise CheckpointFormatError(f"{path}: neither {INDEX} nor {SINGLE} found (expected a HF LLaMA checkpoint)")


class _Reader:
    def __init__(self, weight_map: dict[str, Path]):
        self.weight_map = weight_map
        self._open: dict[Path, object] = {}

    def get(self, key: str) -> np.ndarray:
        from safetensors import safe_open  # noqa: PLC0415

        if key not in self.weight_map:
            raise CheckpointFormatError(f"checkpoint lacks {key!r}")
        file = self.weight_map[key]
        if not file.exists():
            raise CheckpointFormatError(f"{file}: shard named by the index for {key!r} does not exist")
        if file not in self._open:
            self._open[file] = safe_open(str(file), "np")
        return np.asarray(self._open[file].get_tensor(key), np.float32)

    def has(self, key: str) -> bool:
        return key in self.weight_map


def check_config(path: Path, model: Transformer) -> None:
    cfg_path = (path.parent if path.is_file() else path) / "config.json"
    if not cfg_path.exists():
        return
    cfg = json.loads(cfg_path.read_text())
    s = model.shape
    expected = {
        "hidden_size": s.width,
        "num_hidden_layers": s.depth,
        "num_attention_heads": s.heads,
        "num_key_value_heads": s.kv_heads,
        "intermediate_size": s.mlp_dim,
    }
    for key, want in expected.items():
        got = cfg.get(key, s.heads if key == "num_key_value_heads" else None)
        if got != want:
            raise CheckpointFormatError(f"{cfg_path}: {key} = {got}, the model has {want}")
    if "rope_theta" in cfg and float(cfg["rope_theta"]) != s.rope_theta:
        raise CheckpointFormatError(f"{cfg_path}: rope_theta = {cfg['rope_theta']}, the model has {s.rope_theta}")


def load_hf_llama(model: Transformer, path: str | Path) -> dict[str, np.ndarray]:
    """Overwrite `model`'s weights from the checkpoint; returns the text embedding and LM head arrays found
    (`embed_tokens` [V, D], `lm_head` [V, D]) for the caller to use where its vocabulary matches."""
    path = Path(path)
    check_config(path, model)
    reader = _Reader(_weight_map(path))
    s = model.shape
    layers = model.layers

    def stacked(fmt: str, transpose: bool) -> np.ndarray:
        arrs = [reader.get(fmt.format(i)) for i in range(s.depth)]
        return np.stack([a.T if transpose else a for a in arrs])

    for name, hf in _LINEAR.items():
        kernel = getattr(layers, name).kernel
        arr = stacked(f"model.layers.{{}}.{hf}.weight", transpose=True)
        if arr.shape != kernel.shape:
            raise CheckpointFormatError(
                f"{path}: model.layers.N.{hf}.weight is {arr.shape[1:][::-1]}, expected "
                f"{tuple(kernel.shape[1:][::-1])} ([out, in])"
            )
        kernel[...] = jnp.asarray(arr)
    for name, hf in _NORMS.items():
        scale = getattr(layers, name).scale
        scale[...] = jnp.asarray(stacked(f"model.layers.{{}}.{hf}.weight", transpose=False))
    model.final_norm.scale[...] = jnp.asarray(reader.get("model.norm.weight"))
    if reader.has(f"model.layers.{s.depth}.input_layernorm.weight"):
        raise CheckpointFormatError(f"{path}: has more than {s.depth} layers")
    extras = {}
    for key, name in (("model.embed_tokens.weight", "embed_tokens"), ("lm_head.weight", "lm_head")):
        if reader.has(key):
            extras[name] = reader.get(key)
    return extras


def save_hf_llama(directory: str | Path, tensors: dict[str, np.ndarray], shards: int = 1) -> None:
    """Write `tensors` (HF key -> array) as safetensors, sharded with an index json when shards > 1."""
    from safetensors.numpy import save_file  # noqa: PLC0415

    directory = Path(directory)
    directory.mkdir(parents=True, exist_ok=True)
    keys = sorted(tensors)
    if shards == 1:
        save_file({k: tensors[k] for k in keys}, str(directory / SINGLE))
        return
    weight_map = {}
    for i in range(shards):
        name = f"model-{i + 1:05d}-of-{shards:05d}.safetensors"
        part = keys[i::shards]
        save_file({k: tensors[k] for k in part}, str(directory / name))
        weight_map.update({k: name for k in part})
    (directory / INDEX).write_text(json.dumps({"metadata": {}, "weight_map": weight_map}, indent=1))


def transformer_to_hf(model: Transformer) -> dict[str, np.ndarray]:
    """The decoder's weights in HF layout (the inverse of `load_hf_llama`, for export and round-trip tests)."""
    out = {}
    for name, hf in _LINEAR.items():
        k = np.asarray(getattr(model.layers, name).kernel[...])
        out.update({f"model.layers.{i}.{hf}.weight": np.ascontiguousarray(k[i].T) for i in range(model.shape.depth)})
    for name, hf in _NORMS.items():
        sc = np.asarray(getattr(model.layers, name).scale[...])
        out.update({f"model.layers.{i}.{hf}.weight": sc[i] for i in range(model.shape.depth)})
    out["model.norm.weight"] = np.asarray(model.final_norm.scale[...])
    return out
