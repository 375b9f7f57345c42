"""tokenizer: train the image tokenizer (conv autoencoder + FSQ) on the `videos`, then tokenise videos and demos.

Builds three artifacts, in order, from one config and seed:
- `tokenizer`: weights (`params.npz`), shape (`tokenizer.json`), the training log (`metrics.jsonl`) and a picture of
  held-out frames over their reconstructions (`reconstructions.png`); the manifest has the held-out PSNR and the
  code usage (perplexity, codes used of the codebook).
- `image_tokens` (videos) and `demo_image_tokens` (demos): `tokens.npz` maps each episode file to int32 [T, N]
  (N = tokens per frame, row-major over the token grid), plus a copy of `tokenizer.json`.
Usage:
    python -m stages.tokenizer --preset tiny --seed 0
"""

from __future__ import annotations

import functools
import io
import json
from collections import deque
from collections.abc import Mapping
from pathlib import Path

import cv2
import jax
import jax.numpy as jnp
import numpy as np
from flax import nnx

from stages.runner import Payload, Stage
from stages.runner import main as runner_main
from vipra_jax.artifacts import Artifact
from vipra_jax.config import Config, ConfigError
from vipra_jax.data import episode_paths, read_episodes
from vipra_jax.data.clips import ClipDataset, Prefetcher, StreamingClips
from vipra_jax.data.episode import holdout_split
from vipra_jax.data.mcap_io import iter_episodes
from vipra_jax.loaders.tokenizer import load_tokenizer, tokenizer_shape
from vipra_jax.models import nsvq
from vipra_jax.models.lpips import LPIPS
from vipra_jax.models.vq_tokenizer import VQTokenizer, psnr
from vipra_jax.train.params_io import state_to_npz
from vipra_jax.train.run import train_model

SCHEMA_VERSION = 1
TOKENS_SCHEMA_VERSION = 1
EVAL_FRAMES = 256
PICTURE_FRAMES = 8


def make_loss_fn(lpips_weight: float, lpips_graphdef):
    def loss_fn(model: VQTokenizer, batch, step, key, frozen):
        del step, key
        x = batch["frames"][:, 0].astype(jnp.float32) / 255.0
        recon, idx = model(x)
        l1 = jnp.mean(jnp.abs(recon - x))
        metrics = {"l1": l1, "psnr": psnr(recon, x)}
        loss = l1
        if lpips_weight > 0:
            lp = jnp.mean(nnx.merge(lpips_graphdef, frozen)(recon * 2 - 1, x * 2 - 1))
            loss, metrics["lpips"] = loss + lpips_weight * lp, lp
        counts = nsvq.usage(idx, model.shape.codebook_size)
        metrics.update(loss=loss, batch_perplexity=nsvq.perplexity(counts))
        return loss, metrics

    return loss_fn


def tokenize_frames(model: VQTokenizer, frames: np.ndarray, batch: int) -> np.ndarray:
    """int32 [T, N] tokens of uint8 frames [T, H, W, 3], in fixed-size calls (one compiled shape)."""
    return tokenize_episodes(model, [frames], batch)[0]


def tokenize_episodes(model: VQTokenizer, frame_arrays, batch: int) -> list[np.ndarray]:
    """int32 [T_i, N] tokens of each uint8 [T_i, H, W, 3] of `frame_arrays` (consumed one by one).

    The frames of all arrays go through one compiled shape in `batch`-frame calls that span arrays (no padding
    per episode, no compile per call), and call k+1 is dispatched before call k's tokens are fetched, so host,
    transfer and compute overlap. A frame's tokens do not depend on the rest of its batch (up to rounding: convolutions
    round differently at another `batch`, so `tokenizer.token_batch` is in the id).
    """
    graphdef, state = nnx.split(model)
    fn = _tokenize_batch(graphdef)
    lengths, out, inflight = [], [], deque()
    buf, held = [], 0  # frames not yet sent

    def send(chunk: np.ndarray) -> None:
        padded = np.concatenate([chunk, np.repeat(chunk[-1:], batch - len(chunk), 0)])
        inflight.append((fn(state, jnp.asarray(padded)), len(chunk)))
        if len(inflight) > 1:
            ids, n = inflight.popleft()
            out.append(np.asarray(ids)[:n])

    for frames in frame_arrays:
        lengths.append(len(frames))
        buf.append(frames)
        held += len(frames)
        if held >= batch:
            pool = np.concatenate(buf)
            full = len(pool) // batch * batch
            for start in range(0, full, batch):
                send(pool[start : start + batch])
            buf, held = ([pool[full:]] if full < len(pool) else []), len(pool) - full
    if held:
        send(np.concatenate(buf))
    out += [np.asarray(ids)[:n] for ids, n in inflight]
    if not lengths:
        return []
    flat = np.concatenate(out).reshape(sum(lengths), -1).astype(np.int32)
    return np.split(flat, np.cumsum(lengths)[:-1])


@functools.cache
def _tokenize_batch(graphdef):
    """The jitted tokenizer of one model structure (cached, so repeated calls reuse the compiled function)."""

    @jax.jit
    def fn(state, x):
        return nnx.merge(graphdef, state).tokenize(x.astype(jnp.float32) / 255)

    return fn


def evaluate(model: VQTokenizer, frames: np.ndarray, batch: int) -> tuple[dict, np.ndarray]:
    """Held-out PSNR and code usage; returns (metrics, reconstructions uint8)."""
    tokens = tokenize_frames(model, frames, batch)
    g = model.shape.grid
    decode = jax.jit(lambda m, t: m.detokenize(t))
    recon = np.concatenate(
        [
            np.asarray(decode(model, jnp.asarray(tokens[i : i + batch].reshape(-1, g, g))))
            for i in range(0, len(tokens), batch)
        ]
    )
    x = frames.astype(np.float32) / 255
    mse = float(np.mean((recon - x) ** 2))
    counts = np.bincount(tokens.reshape(-1), minlength=model.shape.codebook_size)
    metrics = {
        "psnr": float(-10 * np.log10(max(mse, 1e-10))),
        "l1": float(np.mean(np.abs(recon - x))),
        "perplexity": float(nsvq.perplexity(jnp.asarray(counts))),
        "codes_used": int((counts > 0).sum()),
        "codebook_size": model.shape.codebook_size,
        "frames": len(frames),
    }
    return metrics, (recon * 255 + 0.5).astype(np.uint8)


def picture(frames: np.ndarray, recon: np.ndarray) -> bytes:
    """PNG: originals on the top row, reconstructions below."""
    top, bottom = np.concatenate(list(frames), axis=1), np.concatenate(list(recon), axis=1)
    ok, png = cv2.imencode(".png", np.concatenate([top, bottom], axis=0)[..., ::-1])
    if not ok:
        raise RuntimeError("tokenizer: could not encode the reconstruction picture")
    return png.tobytes()


def run_tokenizer(cfg: Config, inputs: Mapping[str, Artifact], seed: int, *, work_dir: Path) -> Payload:
    c = cfg.tokenizer
    shape = tokenizer_shape(cfg)
    paths = episode_paths(inputs["videos"].path / "episodes")
    train_ids, held_ids = holdout_split(len(paths), c.holdout_every)
    if c.runtime.stream:  # frames decoded from the files on demand: memory holds the index, never the corpus
        data = StreamingClips([paths[i] for i in train_ids], frames=1)
        held = StreamingClips([paths[i] for i in held_ids or train_ids], frames=1)
    else:
        episodes = read_episodes(paths)
        data = ClipDataset([episodes[i] for i in train_ids], frames=1)
        held = ClipDataset([episodes[i] for i in held_ids or train_ids], frames=1)
    if data.image_hw != (cfg.data.image_size,) * 2:
        raise ConfigError(f"data.image_size: {cfg.data.image_size}, but the videos have {data.image_hw} frames")
    model = lambda: VQTokenizer(shape, rngs=nnx.Rngs(seed))  # noqa: E731  (built sharded in train_model)
    lpips = LPIPS("alex") if c.lpips_weight > 0 else None
    lp_graphdef, lp_state = nnx.split(lpips) if lpips is not None else (None, None)
    trained, last = train_model(
        model,
        c.optim,
        make_loss_fn(c.lpips_weight, lp_graphdef),
        Prefetcher(lambda step: {"frames": data.batch(step, c.run.batch_size, seed)}, depth=c.runtime.prefetch),
        c.run,
        c.runtime,
        work_dir,
        seed=seed,
        section="tokenizer",
        frozen=lp_state,
    )
    # the evaluation frames: a fixed sample of the held-out episodes' frames (one clip of 1 frame = one frame)
    pick = np.random.default_rng([seed, 11]).permutation(len(held))[: min(EVAL_FRAMES, len(held))]
    pool = np.stack([held.clip(int(i))[0] for i in np.sort(pick)])
    stats, recon = evaluate(trained, pool, c.token_batch)
    stats["held_out_episodes"] = len(held_ids)
    files = {
        "params.npz": state_to_npz(nnx.state(trained)),
        "tokenizer.json": shape.to_json(),
        "metrics.jsonl": (work_dir / "metrics.jsonl").read_bytes(),
        "eval.json": json.dumps(stats, indent=1).encode(),
        "reconstructions.png": picture(pool[:PICTURE_FRAMES], recon[:PICTURE_FRAMES]),
    }
    metrics = {
        "steps": c.run.steps,
        "train_frames": len(data),
        **{f"train/{k}": float(np.asarray(last[k])) for k in ("loss", "l1", "psnr", "lpips") if k in last},
        **{f"eval/{k}": v for k, v in stats.items()},
    }
    return Payload(files=files, metrics=metrics)


def _run_tokens(role: str, cfg: Config, inputs: Mapping[str, Artifact], seed: int) -> Payload:
    del seed  # tokenising is deterministic given the model
    model = load_tokenizer(inputs["tokenizer"])
    root = inputs[role].path
    paths = episode_paths(root / "episodes")

    def frames_of(episodes):  # decoded ahead on threads; a few episodes in memory at a time
        for path, ep in zip(paths, episodes, strict=True):
            if ep.image_hw != (model.shape.image_size,) * 2:
                raise ConfigError(f"{path}: frames are {ep.image_hw}, the tokenizer takes {model.shape.image_size} px")
            yield ep.frames

    per_episode = tokenize_episodes(model, frames_of(iter_episodes(paths)), cfg.tokenizer.token_batch)
    tokens = {str(p.relative_to(root)): t for p, t in zip(paths, per_episode, strict=True)}
    buf = io.BytesIO()
    np.savez(buf, **tokens)
    counts = np.bincount(np.concatenate([t.reshape(-1) for t in tokens.values()]), minlength=model.shape.codebook_size)
    return Payload(
        files={"tokens.npz": buf.getvalue(), "tokenizer.json": inputs["tokenizer"].file("tokenizer.json").read_bytes()},
        metrics={
            "episodes": len(tokens),
            "frames": int(sum(len(t) for t in tokens.values())),
            "tokens_per_frame": model.shape.tokens_per_frame,
            "perplexity": float(nsvq.perplexity(jnp.asarray(counts))),
            "codes_used": int((counts > 0).sum()),
        },
    )


def run_image_tokens(cfg, inputs, seed):
    return _run_tokens("videos", cfg, inputs, seed)


def run_demo_image_tokens(cfg, inputs, seed):
    return _run_tokens("demos", cfg, inputs, seed)


TOKENIZER = Stage(
    "tokenizer",
    SCHEMA_VERSION,
    ("data.image_size", "tokenizer"),
    {"videos": "videos"},
    run_tokenizer,
    "Train the image tokenizer (conv autoencoder + FSQ) on the video frames.",
    resumable=True,
)
IMAGE_TOKENS = Stage(
    "image_tokens",
    TOKENS_SCHEMA_VERSION,
    ("tokenizer.token_batch",),  # the model itself comes in as the `tokenizer` input
    {"tokenizer": "tokenizer", "videos": "videos"},
    run_image_tokens,
    "Image tokens of every frame of the videos.",
)
DEMO_IMAGE_TOKENS = Stage(
    "demo_image_tokens",
    TOKENS_SCHEMA_VERSION,
    ("tokenizer.token_batch",),
    {"tokenizer": "tokenizer", "demos": "demos"},
    run_demo_image_tokens,
    "Image tokens of every frame of the demos.",
)


def main(argv=None) -> int:
    return runner_main([TOKENIZER, IMAGE_TOKENS, DEMO_IMAGE_TOKENS], argv, prog="python -m stages.tokenizer")


if __name__ == "__main__":
    raise SystemExit(main())
