"""pretrain: train the multimodal video model on the videos' image tokens, latent labels and instructions.

Inputs: `videos` (instructions, from the episodes' metadata), `labels` (latent action chunks of the videos, from
`make latent`), `image_tokens` and the `tokenizer` that made them (from `make tokenizer`). Output `pretrain`: weights
(`params.npz`), the model's shape (`model.json`), the text tokenizer (`text_tokenizer.json`, BPE only), the training
log (`metrics.jsonl`), validation losses on held-out episodes (`eval.json`, also in the manifest) and
`predictions.png` (frame t, true and predicted frame t+H of held-out windows, decoded by the tokenizer).
Usage:
    python -m stages.pretrain --preset tiny --seed 0 [--pretrain.text_encoder bpe] [--pretrain.future_frame false]
"""

from __future__ import annotations

import dataclasses
import json
from collections.abc import Mapping
from pathlib import Path

import cv2
import jax
import numpy as np
from flax import nnx

from stages.runner import Payload, Stage
from stages.runner import main as runner_main
from stages.tokenizer import load_tokenizer, load_tokens
from vipra_jax.artifacts import Artifact
from vipra_jax.config import Config, ConfigError
from vipra_jax.data import episode_paths, read_episode_meta
from vipra_jax.data.episode import holdout_split
from vipra_jax.data.token_windows import MixtureWindows, TokenWindows, instruction_table
from vipra_jax.models.hf_llama import load_hf_llama
from vipra_jax.models.text import BPETokenizer, MiniLM
from vipra_jax.models.transformer import TransformerShape
from vipra_jax.models.video_model import VideoModel, VideoModelShape
from vipra_jax.models.vq_tokenizer import VQTokenizer
from vipra_jax.train.optim import OptimConfig
from vipra_jax.train.params_io import load_npz_into, state_to_npz
from vipra_jax.train.pretrain_objective import PretrainWeights, make_loss_fn, pretrain_losses
from vipra_jax.train.run import RunConfig, train_model

SCHEMA_VERSION = 1
PICTURE_WINDOWS = 8


def transformer_shape(cfg: Config) -> TransformerShape:
    c = cfg.pretrain
    try:
        return TransformerShape(
            width=c.width,
            depth=c.depth,
            heads=c.heads,
            kv_heads=c.kv_heads,
            mlp_dim=c.mlp_dim,
            rope_theta=c.rope_theta,
            dtype=c.dtype,
            scan_layers=c.scan_layers,
            remat=c.remat,
        )
    except ValueError as e:
        raise ConfigError(f"pretrain: {e}") from None


def model_shape(cfg: Config, text_vocab: int, image_codes: int, image_tokens: int, latent_codes: int, codes: int):
    c = cfg.pretrain
    if not 1 <= c.latent_chunk <= cfg.data.horizon:
        raise ConfigError(f"pretrain.latent_chunk: expected 1..data.horizon={cfg.data.horizon}, got {c.latent_chunk}")
    if c.text_len < 2:
        raise ConfigError(f"pretrain.text_len: expected >= 2, got {c.text_len}")
    return VideoModelShape(
        transformer=transformer_shape(cfg),
        text_encoder=c.text_encoder,
        text_vocab=text_vocab,
        text_len=c.text_len,
        image_codes=image_codes,
        image_tokens=image_tokens,
        latent_codes=latent_codes,
        codes_per_transition=codes,
        latent_chunk=c.latent_chunk,
        future_frame=c.future_frame,
        latent_actions=c.latent_actions,
    )


def shape_to_json(shape: VideoModelShape) -> bytes:
    return json.dumps(dataclasses.asdict(shape), indent=1, sort_keys=True).encode()


def shape_from_json(text: str) -> VideoModelShape:
    d = json.loads(text)
    return VideoModelShape(**{**d, "transformer": TransformerShape(**d["transformer"])})


def text_rows(cfg: Config, table: list[str], bpe: BPETokenizer | None) -> dict[str, np.ndarray]:
    """One row per distinct instruction: BPE ids or frozen MiniLM features, with the validity mask."""
    n = cfg.pretrain.text_len
    if bpe is not None:
        ids, valid = bpe.encode(table, n)
        return {"text_ids": ids, "text_valid": valid}
    features, valid = MiniLM().features(table, n)
    return {"text_features": features, "text_valid": valid}


SOURCES = ("", "_2")  # role suffixes: the corpus is one (videos, labels, image_tokens) triple or two, mixed


def load_inputs(inputs: Mapping[str, Artifact], suffix: str = ""):
    """Per video episode of one source: image tokens [T, N], latent labels [T, H, C], instruction; plus the shapes
    they imply. `suffix` "_2" reads the second source (`videos_2`, `labels_2`, `image_tokens_2`)."""
    role = lambda r: r + suffix  # noqa: E731
    videos, labels_art = inputs[role("videos")], inputs[role("labels")]
    for r in (role("image_tokens"), role("labels")):
        made_from = inputs[r].manifest["inputs"].get("videos")
        if made_from != videos.id:
            raise ConfigError(
                f"--input {r}: {inputs[r].stage}/{inputs[r].id} was made from videos/{made_from}, "
                f"not from the videos/{videos.id} given"
            )
    tokens_art = inputs[role("image_tokens")]
    if "tokenizer" in inputs and tokens_art.manifest["inputs"]["tokenizer"] != inputs["tokenizer"].id:
        raise ConfigError(
            f"--input {role('image_tokens')}: {tokens_art.id} was made by another tokenizer than "
            f"tokenizer/{inputs['tokenizer'].id}"
        )
    if suffix and labels_art.manifest["inputs"].get("lam") != inputs["labels"].manifest["inputs"].get("lam"):
        raise ConfigError(f"--input {role('labels')}: {labels_art.id} was labelled by another latent model than labels")
    tok_shape, tokens = load_tokens(tokens_art)
    with np.load(labels_art.file("labels.npz")) as z:
        labels = {k: z[k] for k in z.files}
    names, tok, lab, instructions = [], [], [], []
    for path in episode_paths(videos.path / "episodes"):
        key = str(path.relative_to(videos.path))
        meta, steps = read_episode_meta(path)
        for what, table, art in (("image tokens", tokens, tokens_art), ("labels", labels, labels_art)):
            if key not in table:
                raise ConfigError(
                    f"{art.path}: has no {what} for {key} of videos/{videos.id}; rebuild it from these videos"
                )
            if len(table[key]) != steps:
                raise ConfigError(f"{art.path}: {what} for {key}: {len(table[key])} steps, the episode has {steps}")
        names.append(f"{videos.id}/{key}" if suffix else key)
        tok.append(tokens[key])
        lab.append(labels[key])
        instructions.append(meta.instruction)
    latent_codes = int(labels_art.manifest["config"]["latent"]["codebook_size"])
    return names, tok, lab, instructions, tok_shape, latent_codes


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


def prediction_picture(model: VideoModel, tok: VQTokenizer, batch: dict) -> bytes:
    """PNG, one column per window: frame t, the true frame t+H, the predicted one (teacher-forced argmax per token,
    decoded by the tokenizer); without the future-frame segment only the first two rows."""
    g = tok.shape.grid
    rows = [batch["frames"][:, 1], batch["future"]]
    if model.shape.future_frame:
        logits = jax.jit(lambda m, b: m(b)["future"])(model, {k: jax.numpy.asarray(v) for k, v in batch.items()})
        rows.append(np.minimum(np.asarray(logits).argmax(-1), model.shape.image_codes - 1))
    pics = [np.asarray(tok.detokenize(jax.numpy.asarray(r.reshape(-1, g, g)))) for r in rows]
    grid = np.concatenate([np.concatenate(list(p), axis=1) for p in pics], axis=0)
    ok, png = cv2.imencode(".png", (grid[..., ::-1] * 255 + 0.5).astype(np.uint8))
    if not ok:
        raise RuntimeError("pretrain: could not encode the prediction picture")
    return png.tobytes()


def build_model(cfg: Config, shape: VideoModelShape, seed: int) -> VideoModel:
    model = VideoModel(shape, rngs=nnx.Rngs(seed))
    if cfg.pretrain.init_from:
        extras = load_hf_llama(model.transformer, cfg.pretrain.init_from)
        head = extras.get("lm_head")
        if shape.text_encoder == "bpe" and head is not None and head.shape == model.text_head.kernel.shape[::-1]:
            model.text_head.kernel[...] = head.T
            model.text_embed.embedding[...] = extras["embed_tokens"]
    return model


def run_pretrain(cfg: Config, inputs: Mapping[str, Artifact], seed: int, *, work_dir: Path) -> Payload:
    c = cfg.pretrain
    suffixes = [x for x in SOURCES if f"videos{x}" in inputs]
    for x in suffixes[1:]:
        missing = [r + x for r in ("labels", "image_tokens") if r + x not in inputs]
        if missing:
            raise ConfigError(f"--input videos{x} needs {' and '.join(f'--input {m}=ID' for m in missing)}")
    parts = [load_inputs(inputs, x) for x in suffixes]
    names, tokens, labels, instructions = ([y for p in parts for y in p[i]] for i in range(4))
    tok_shape, latent_codes = parts[0][4], parts[0][5]
    source_of = np.concatenate([np.full(len(p[0]), i) for i, p in enumerate(parts)])
    train_ids, held_ids = [], []
    for i in range(len(parts)):  # every source gives its own held-out episodes
        members = np.flatnonzero(source_of == i)
        tr, he = holdout_split(len(members), c.holdout_every)
        train_ids += members[tr].tolist()
        held_ids += members[he].tolist()
    table, rows = instruction_table(instructions)
    bpe = BPETokenizer.train([instructions[i] for i in train_ids], c.bpe_vocab) if c.text_encoder == "bpe" else None
    text = text_rows(cfg, table, bpe)
    shape = model_shape(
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
    model = build_model(cfg, shape, seed) if c.init_from else (lambda: build_model(cfg, shape, seed))
    optim = OptimConfig(
        lr=c.lr, weight_decay=c.weight_decay, max_grad_norm=c.max_grad_norm, warmup_steps=c.warmup_steps
    )
    run = RunConfig(c.steps, c.batch_size, seed, c.fsdp, c.log_every, c.checkpoint_every, c.max_to_keep, "pretrain")
    weights = PretrainWeights(c.latent_action_weight, c.latent_state_weight, c.text_weight)
    trained, last = train_model(
        model, optim, make_loss_fn(weights), lambda step: train.batch(step, c.batch_size, seed), run, work_dir
    )
    val = evaluate(trained, held, c.eval_windows, c.batch_size, seed)
    mixed = isinstance(train, MixtureWindows)
    drawn = train.counts(c.steps, c.batch_size, seed) if mixed else None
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
        "model.json": shape_to_json(shape),
        "metrics.jsonl": (work_dir / "metrics.jsonl").read_bytes(),
        "eval.json": json.dumps({"validation": val, "held_out_episodes": len(held_ids)}, indent=1).encode(),
    }
    if bpe is not None:
        files["text_tokenizer.json"] = bpe.spec.encode()
    metrics = {
        "steps": c.steps,
        "windows": len(train),
        "sequence_length": shape.seq_len,
        "params": int(sum(x.size for x in jax.tree.leaves(nnx.state(trained, nnx.Param)))),
        "instructions": len(table),
        "sources": sources,
        **{f"train/{k}": float(np.asarray(v)) for k, v in last.items() if k == "loss" or k.startswith("ce/")},
        **{f"val/{k}": v for k, v in val.items()},
    }
    return Payload(files=files, metrics=metrics)


def load_pretrained(art: Artifact) -> tuple[VideoModel, BPETokenizer | None]:
    """The trained model of a `pretrain` artifact and its BPE text tokenizer (None with MiniLM)."""
    shape = shape_from_json(art.file("model.json").read_text())
    model = VideoModel(shape, rngs=nnx.Rngs(0))
    load_npz_into(model, art.file("params.npz"))
    bpe = BPETokenizer(art.file("text_tokenizer.json").read_text()) if shape.text_encoder == "bpe" else None
    return model, bpe


PRETRAIN = Stage(
    "pretrain",
    SCHEMA_VERSION,
    ("data", "pretrain"),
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
