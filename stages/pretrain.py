"""pretrain: train the multimodal video model on the videos' image tokens, latent labels and instructions.

Inputs: `videos` (instructions, from the episodes' metadata; with `pretrain.model.pixel_encoder resnet` also the
frames t-1, t of every window, for the pixel tokens), `labels` (latent action chunks of the videos, from
`make latent`), `image_tokens` and the `tokenizer` that made them (from `make tokenizer`). Output `pretrain`: weights
(`params.npz`), the model's shape (`model.json`), the text tokenizer (`text_tokenizer.json`, BPE only), the training
log (`metrics.jsonl`), validation losses on held-out episodes (`eval.json`, also in the manifest),
`predictions.png` (frame t, true and predicted frame t+H of held-out windows, decoded by the tokenizer) and the
weights at each of `pretrain.run.snapshot_steps` (`snapshots/step_NNNNN/params.npz`: `finetune.pretrain_step`).
Usage:
    python -m stages.pretrain --preset tiny --seed 0 [--pretrain.model.text_encoder bpe]
        [--pretrain.model.future_frame false] [--pretrain.model.pixel_encoder resnet]
"""

from __future__ import annotations

import json
from collections.abc import Mapping
from pathlib import Path

import cv2
import jax
import numpy as np
from flax import nnx

from stages.runner import Payload, Stage
from stages.runner import main as runner_main
from vipra_jax.artifacts import Artifact
from vipra_jax.config import Config, ConfigError
from vipra_jax.data.episode import holdout_split
from vipra_jax.data.token_corpus import load_corpus_frames, load_token_corpus
from vipra_jax.data.token_windows import MixtureWindows, TokenWindows, instruction_table
from vipra_jax.loaders.tokenizer import load_tokenizer
from vipra_jax.loaders.video_model import build_video_model, video_shape, video_shape_to_json
from vipra_jax.models.batch import TokenBatch
from vipra_jax.models.text import BPETokenizer, text_rows
from vipra_jax.models.video_model import VideoModel
from vipra_jax.models.vq_tokenizer import VQTokenizer
from vipra_jax.train.params_io import state_to_npz
from vipra_jax.train.pretrain_objective import PretrainWeights, make_loss_fn, pretrain_losses
from vipra_jax.train.run import train_model
from vipra_jax.train.snapshots import snapshot_name

SCHEMA_VERSION = 1
PICTURE_WINDOWS = 8


SOURCES = ("", "_2")  # role suffixes: the corpus is one (videos, labels, image_tokens) triple or two, mixed


def evaluate(model: VideoModel, windows: TokenWindows, count: int, batch: int, seed: int) -> dict[str, float]:
    """Mean validation CE/accuracy per term over `count` fixed windows (rounded down to whole batches)."""
    ids = np.random.default_rng([seed, 13]).permutation(len(windows))[: max(count, batch)]
    ids = np.resize(ids, max(batch, len(ids) - len(ids) % batch))
    fn = jax.jit(pretrain_losses)
    sums: dict[str, float] = {}
    n = 0
    for start in range(0, len(ids), batch):
        terms = jax.device_get(fn(model, windows.gather(ids[start : start + batch])))
        for k, v in terms.items():
            sums[k] = sums.get(k, 0.0) + float(v)
        n += 1
    return {k: v / n for k, v in sums.items()}


def prediction_picture(model: VideoModel, tok: VQTokenizer, batch: TokenBatch) -> bytes:
    """PNG, one column per window: frame t, the true frame t+H, the predicted one (teacher-forced argmax per token,
    decoded by the tokenizer); without the future-frame segment only the first two rows."""
    g = tok.shape.grid
    rows = [batch.obs.frames[:, 1], batch.obs.future]
    if model.shape.future_frame:
        logits = jax.jit(lambda m, b: m(b)["future"])(model, jax.tree.map(jax.numpy.asarray, batch))
        rows.append(np.minimum(np.asarray(logits).argmax(-1), model.shape.image_codes - 1))
    pics = [np.asarray(tok.detokenize(jax.numpy.asarray(r.reshape(-1, g, g)))) for r in rows]
    grid = np.concatenate([np.concatenate(list(p), axis=1) for p in pics], axis=0)
    ok, png = cv2.imencode(".png", (grid[..., ::-1] * 255 + 0.5).astype(np.uint8))
    if not ok:
        raise RuntimeError("pretrain: could not encode the prediction picture")
    return png.tobytes()


def _pixel_frames(
    inputs: Mapping[str, Artifact], suffixes: list[str], names: list[str], tokens: list[np.ndarray], size: int
) -> list[np.ndarray]:
    """Every episode's frames (uint8 [T, size, size, 3], in the corpus order), checked against its tokens: the
    pixel tokens see the frames the tokenizer saw, at the size the closed loop renders."""
    frames = [f for x in suffixes for f in load_corpus_frames(inputs, x)]
    for name, f, tok in zip(names, frames, tokens, strict=True):
        if f.dtype != np.uint8 or f.shape != (len(tok), size, size, 3):
            raise ConfigError(
                f"pretrain.model.pixel_encoder: {name}: frames {f.dtype} {list(f.shape)}, expected uint8 "
                f"[T={len(tok)}, {size}, {size}, 3] (its image tokens' steps, the tokenizer's frame size)"
            )
    return frames


def run_pretrain(cfg: Config, inputs: Mapping[str, Artifact], seed: int, *, work_dir: Path) -> Payload:
    c, m = cfg.pretrain, cfg.pretrain.model
    suffixes = [x for x in SOURCES if f"videos{x}" in inputs]
    for x in suffixes[1:]:
        missing = [r + x for r in ("labels", "image_tokens") if r + x not in inputs]
        if missing:
            raise ConfigError(f"--input videos{x} needs {' and '.join(f'--input {m}=ID' for m in missing)}")
    parts = [load_token_corpus(inputs, x) for x in suffixes]
    names, tokens, labels, instructions = ([y for p in parts for y in p[i]] for i in range(4))
    tok_shape, latent_codes = parts[0][4], parts[0][5]
    frames = _pixel_frames(inputs, suffixes, names, tokens, tok_shape.image_size) if m.pixel_encoder != "none" else None
    source_of = np.concatenate([np.full(len(p[0]), i) for i, p in enumerate(parts)])
    train_ids, held_ids = [], []
    for i in range(len(parts)):  # every source gives its own held-out episodes
        members = np.flatnonzero(source_of == i)
        tr, he = holdout_split(len(members), c.holdout_every)
        train_ids += members[tr].tolist()
        held_ids += members[he].tolist()
    table, rows = instruction_table(instructions)
    bpe = BPETokenizer.train([instructions[i] for i in train_ids], m.bpe_vocab) if m.text_encoder == "bpe" else None
    text = text_rows(m.text_encoder, m.text_len, table, bpe)
    shape = video_shape(
        cfg,
        bpe.vocab_size if bpe else 0,
        tok_shape.codebook_size,
        tok_shape.tokens_per_frame,
        latent_codes,
        labels[0].shape[-1],
    )

    def windows(ids):
        ids = np.asarray(ids, np.int64)
        return TokenWindows(
            [tokens[i] for i in ids],
            [labels[i] for i in ids],
            rows[ids],
            cfg.data.horizon,
            text,
            [names[i] for i in ids],
            images=None if frames is None else [frames[i] for i in ids],  # the same arrays: frames held once
            future_images=False,
        )

    if len(parts) == 1:
        train = windows(train_ids)
    else:
        per_source = [windows([i for i in train_ids if source_of[i] == s]) for s in range(len(parts))]
        if c.mix_weights and len(c.mix_weights) != len(parts):
            raise ConfigError(f"pretrain.mix_weights: {len(c.mix_weights)} weights for {len(parts)} sources")
        train = MixtureWindows(per_source, list(c.mix_weights) or [len(w) for w in per_source])
    held = windows(held_ids or train_ids)
    # fresh weights are built sharded inside train_model's jit; outside ones (init_from) eagerly, then loaded
    model = build_video_model(cfg, shape, seed) if c.init_from else (lambda: build_video_model(cfg, shape, seed))
    weights = PretrainWeights(c.latent_action_weight, c.latent_state_weight, c.text_weight)
    batch = c.run.batch_size
    trained, last = train_model(
        model,
        c.optim,
        make_loss_fn(weights),
        lambda step: train.batch(step, batch, seed),
        c.run,
        c.runtime,
        work_dir,
        seed=seed,
        section="pretrain",
    )
    val = evaluate(trained, held, c.eval_windows, batch, seed)
    mixed = isinstance(train, MixtureWindows)
    drawn = train.counts(c.run.steps, batch, seed) if mixed else None
    sources = []
    for i, x in enumerate(suffixes):
        row = {"videos": inputs[f"videos{x}"].id, "episodes": int((source_of == i).sum())}
        if mixed:
            row.update(windows=len(train.sources[i]), weight=float(train.weights[i]), samples=int(drawn[i]))
        sources.append(row)
    picture_ids = np.random.default_rng([seed, 17]).permutation(len(held))[:PICTURE_WINDOWS]
    files = {
        "predictions.png": prediction_picture(trained, load_tokenizer(inputs["tokenizer"]), held.gather(picture_ids)),
        "params.npz": state_to_npz(nnx.state(trained)),
        "model.json": video_shape_to_json(shape),
        "metrics.jsonl": (work_dir / "metrics.jsonl").read_bytes(),
        "eval.json": json.dumps({"validation": val, "held_out_episodes": len(held_ids)}, indent=1).encode(),
        # the pretraining budget's weights: `finetune.pretrain_step` starts a policy from one
        **{snapshot_name(s): (work_dir / snapshot_name(s)).read_bytes() for s in c.run.snapshot_steps},
    }
    if bpe is not None:
        files["text_tokenizer.json"] = bpe.spec.encode()
    metrics = {
        "steps": c.run.steps,
        "windows": len(train),
        "sequence_length": shape.seq_len,
        "params": int(sum(x.size for x in jax.tree.leaves(nnx.state(trained, nnx.Param)))),
        "instructions": len(table),
        "sources": sources,
        **{f"train/{k}": float(np.asarray(v)) for k, v in last.items() if k == "loss" or k.startswith("ce/")},
        **{f"val/{k}": v for k, v in val.items()},
    }
    return Payload(files=files, metrics=metrics)


PRETRAIN = Stage(
    "pretrain",
    SCHEMA_VERSION,
    ("data.horizon", "pretrain"),
    {
        "videos": "videos",
        "labels": "labels",
        "image_tokens": "image_tokens",
        "tokenizer": "tokenizer",
        "videos_2": "videos",
        "labels_2": "labels",
        "image_tokens_2": "image_tokens",
    },
    run_pretrain,
    "Pretrain the multimodal video model: future-frame tokens and latent action chunks from text and two frames.",
    resumable=True,
    optional=("videos_2", "labels_2", "image_tokens_2"),  # a second source, mixed by pretrain.mix_weights
)


def main(argv=None) -> int:
    return runner_main([PRETRAIN], argv, prog="python -m stages.pretrain")


if __name__ == "__main__":
    raise SystemExit(main())
