"""The LAM's decoder on real robot videos, quickly: where does its L1 lose to copying frame t?

    python -m evals.lam_videos EPISODES_DIR --preset cpu --steps 300 [--set latent.pixel_loss=berhu ...]

Trains `--preset`'s LAM with the `latent` stage's own step (model, NSVQ, objective with the preset's LPIPS and flow
terms unless `--set` changes them, optimiser) on clips of the episodes in EPISODES_DIR (a `videos` or `demos`
artifact's `episodes/`; every `latent.holdout_every`-th episode held out, as the stage does) and reports, on up to
256 held-out clips, the stage's decoder measures (`lam_stats.decoder_l1s`: L1, copy-L1, shuffled / true, and the
split of the L1 into the pixels that do not change, where the copy is exact, and those that do) and the static
agreement (`code_statistics`). It is the controlled benchmark's training loop on the project's own frames: the
benchmark (evals/lam_controlled.py) says whether the codes carry known motion, this says what the decoder does with
the static scene of a real video. One JSON row per run.
"""

from __future__ import annotations

import argparse
import json
import time
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from evals.lam_controlled import train_lam
from vipra_jax import config as C
from vipra_jax.data import episode_paths, read_episodes
from vipra_jax.data.clips import ClipDataset
from vipra_jax.data.episode import holdout_split
from vipra_jax.models.lam_stats import code_statistics, decoder_l1s

EVAL_CLIPS = 256


def video_clips(episodes_dir: Path, cfg: C.Config, seed: int, n_train: int) -> tuple[np.ndarray, np.ndarray]:
    """(up to `n_train` training clips, held-out clips) as uint8 [N, T, H, W, 3]: the stage's holdout split and
    clip layout, a seeded sample of each."""
    c = cfg.latent
    paths = episode_paths(episodes_dir)
    if len(paths) < 2:
        raise SystemExit(f"{episodes_dir}: {len(paths)} episode files; expected at least 2 (one is held out)")
    episodes = read_episodes(paths)
    train_ids, held_ids = holdout_split(len(paths), c.holdout_every)
    train = ClipDataset([episodes[i] for i in train_ids], c.frames, c.frame_stride)
    held = ClipDataset([episodes[i] for i in held_ids], c.frames, c.frame_stride)
    if train.image_hw != (cfg.data.image_size,) * 2:
        raise SystemExit(
            f"{episodes_dir}: frames are {train.image_hw}, the preset's data.image_size is {cfg.data.image_size}"
        )
    rng = np.random.default_rng([seed, 7])
    pick = lambda d, n: np.stack([d.clip(int(i)) for i in rng.permutation(len(d))[:n]])  # noqa: E731
    return pick(train, n_train), pick(held, EVAL_CLIPS)


def main(argv: Sequence[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m evals.lam_videos", description=__doc__.split("\n")[0])
    ap.add_argument("episodes", type=Path, help="an artifact's episodes/ directory (videos or demos)")
    ap.add_argument("--preset", default="cpu")
    ap.add_argument("--steps", type=int, default=300)
    ap.add_argument("--batch", type=int, default=None, help="default: the preset's latent.run.batch_size")
    ap.add_argument("--train-clips", type=int, default=2048, help="a sample of the training clips (memory)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", help="a config override (repeatable)")
    ap.add_argument("--name", default="", help="the row's label")
    ap.add_argument("--out", default=None, help="append the JSON row to this file")
    args = ap.parse_args(argv)
    pairs = [s.partition("=") for s in args.set]
    if any(not sep for _, sep, _ in pairs):
        raise SystemExit(f"--set: expected KEY=VALUE, got {args.set}")
    overrides = {k: v for k, _, v in pairs}
    base = {"latent.run.steps": args.steps, "latent.max_codebook_update_step": max(int(0.9 * args.steps), 2)}
    if args.batch:
        base["latent.run.batch_size"] = args.batch
    cfg = C.override(C.preset(args.preset), {**base, **overrides})
    train, held = video_clips(args.episodes, cfg, args.seed, args.train_clips)
    t0 = time.perf_counter()
    model, last = train_lam(cfg, train, args.seed)
    l1s = decoder_l1s(model, held, args.seed)
    stats = code_statistics(model, held)
    row = {
        "bench": "lam_videos",
        "name": args.name,
        "episodes": str(args.episodes),
        "preset": args.preset,
        "overrides": overrides,
        "steps": args.steps,
        "batch_size": cfg.latent.run.batch_size,
        "train_clips": len(train),
        "held_clips": len(held),
        "train_l1": round(last.get("l1", float("nan")), 6),
        **{k: round(v, 6) for k, v in l1s.items()},
        "static_agreement": stats["static_agreement"],
        "perplexity": round(stats["perplexity"], 4),
        "unique_codes": stats["unique_codes"],
        "train_s": round(time.perf_counter() - t0, 1),
    }
    print(json.dumps(row))
    if args.out:
        with open(args.out, "a") as f:
            f.write(json.dumps(row) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
