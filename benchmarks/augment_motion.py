"""How much of the frame difference a policy sees under finetune augmentation is the scene's own motion.

    python benchmarks/augment_motion.py [--store DIR] [--demos ID] [--pairs 512] [--seed 0] [--out rows.jsonl]

A policy that reads frames t-1 and t (the token policies' prefix, their pixel encoder, the baseline) can read the
motion from their difference D = x_t - x_{t-1}. Finetune augmentation transforms the two frames first; with
`finetune.augment_frames each` (the official loader) they get two independent crops and colour draws, with
`together` one. For `--pairs` consecutive frame pairs of a demos artifact's training demos this prints, per way of
augmenting (none, the crop alone, the crop and the colour jitter, `finetune.augment_style shift`'s 4 px shift;
each / together):
- `|D|`: the mean absolute difference of the augmented pair (0-255 scale);
- `|D| of a still frame`: the same for a frame paired with itself, i.e. what the augmentation alone puts between two
  frames when nothing moved;
- `corr(D, D_motion)`: the correlation over pixels, pooled over the pairs, of that difference with the motion as
  frame t's view shows it (both frames through frame t's draw): 1 where what the policy sees between its two frames
  is the motion, ~0 where the augmentation's own difference drowns it.
Both frames go through the same `data.augment` code the finetune step runs (`augment_with_keys`,
`finetune_objective.augment_keys`).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from vipra_jax.artifacts import ArtifactError
from vipra_jax.data.augment import AugmentConfig, augment_with_keys, shift_with_keys
from vipra_jax.data.demos import demo_files
from vipra_jax.data.mcap_io import read_episode
from vipra_jax.store_env import add_store_arg, store_from_arg
from vipra_jax.train.finetune_objective import augment_keys

CROP_ONLY = dataclasses.replace(AugmentConfig(), colour_p=0.0)
WAYS = (("none", None, "each"), ("crop", CROP_ONLY, "each"), ("crop", CROP_ONLY, "together"))
WAYS += (("crop + colour", AugmentConfig(), "each"), ("crop + colour", AugmentConfig(), "together"))
WAYS += (("shift 4 px", "shift", "each"), ("shift 4 px", "shift", "together"))  # finetune.augment_style shift


def frame_pairs(demos, pairs: int, seed: int) -> np.ndarray:
    """`pairs` consecutive (t-1, t) frame pairs of the training demos, drawn uniformly: uint8 [N, 2, H, W, 3]."""
    train, _ = demo_files(demos, 0)
    frames = [read_episode(demos.path / f).frames for f in train]
    index = [(i, t) for i, fr in enumerate(frames) for t in range(1, len(fr))]
    if not index:
        raise ArtifactError(f"{demos.stage}/{demos.id}: no training demo has two frames")
    rng = np.random.default_rng(seed)
    pick = rng.choice(len(index), size=min(pairs, len(index)), replace=False)
    return np.stack([frames[index[k][0]][index[k][1] - 1 : index[k][1] + 1] for k in sorted(pick)])


def _augment(key, x: np.ndarray, cfg: AugmentConfig | str | None, frames: str) -> tuple[np.ndarray, np.ndarray]:
    """x [N, 2, H, W, 3] in [0, 1] through the finetune step's draw (pairs keyed as the step keys frames t-1, t),
    and the same pairs with both frames through frame t's draw (the motion as frame t's view shows it)."""
    if cfg is None:
        return x, x
    n = x.shape[0]
    keys = augment_keys(key, n, False, frames)
    flat = jnp.asarray(x.reshape(n * 2, *x.shape[2:]))

    def run(k):
        out = shift_with_keys(k, flat, 4) if cfg == "shift" else augment_with_keys(k, flat, cfg)
        return np.asarray(out).reshape(x.shape)

    return run(keys), run(jnp.repeat(keys[1::2], 2, axis=0))


def measure(pairs: np.ndarray, seed: int = 0) -> list[dict]:
    x = pairs.astype(np.float32) / 255.0
    still = np.repeat(x[:, 1:], 2, axis=1)  # frame t twice: nothing moved
    rows = []
    for i, (name, cfg, frames) in enumerate(WAYS):
        key = jax.random.fold_in(jax.random.key(seed), i)
        a, ref = _augment(key, x, cfg, frames)
        s, _ = _augment(key, still, cfg, frames)
        d, motion = (a[:, 1] - a[:, 0]).ravel(), (ref[:, 1] - ref[:, 0]).ravel()
        corr = float(np.corrcoef(d, motion)[0, 1]) if d.std() > 0 and motion.std() > 0 else float("nan")
        rows.append(
            {
                "augment": name,
                "frames": frames if cfg is not None else "-",
                "mean_abs_diff": float(np.abs(d).mean() * 255),
                "still_mean_abs_diff": float(np.abs(s[:, 1] - s[:, 0]).mean() * 255),
                "corr_with_motion": corr,
                "pairs": int(len(pairs)),
            }
        )
    return rows


def table(rows: list[dict]) -> str:
    lines = [
        "| augmentation | frames | \\|D\\| | \\|D\\| of a still frame | corr(D, D_motion) |",
        "|---|---|---|---|---|",
    ]
    for r in rows:
        lines.append(
            f"| {r['augment']} | {r['frames']} | {r['mean_abs_diff']:.2f} | {r['still_mean_abs_diff']:.2f} | "
            f"{r['corr_with_motion']:.3f} |"
        )
    return "\n".join(lines)


def pair_args(doc: str, argv: list[str] | None, extra=lambda ap: None) -> argparse.Namespace:
    """The frame-pair benchmarks' command line (this one's, `augment_tokens.py`'s): --store, --demos, --pairs,
    --seed, --out, and what `extra` adds."""
    ap = argparse.ArgumentParser(description=doc.split("\n\n")[0])
    add_store_arg(ap)
    ap.add_argument("--demos", default=None, help="a demos artifact id (prefix); default: the store's latest")
    extra(ap)
    ap.add_argument("--pairs", type=int, default=512)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out", type=Path, default=None, help="append the rows as JSON lines")
    args = ap.parse_args(argv)
    if args.pairs < 1:
        ap.error(f"--pairs: expected >= 1, got {args.pairs}")
    return args


def append_rows(out: Path | None, rows: list[dict]) -> None:
    if out:
        with out.open("a") as f:
            f.writelines(json.dumps(r) + "\n" for r in rows)


def main(argv: list[str] | None = None) -> int:
    args = pair_args(__doc__, argv)
    store = store_from_arg(args.store)
    try:
        demos = store.find(f"demos/{args.demos}") if args.demos else store.latest("demos")
        rows = measure(frame_pairs(demos, args.pairs, args.seed), args.seed)
    except ArtifactError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    for r in rows:
        r["demos"] = demos.id
    print(f"demos/{demos.id}: {rows[0]['pairs']} frame pairs of its training demos")
    print(table(rows))
    append_rows(args.out, rows)
    return 0


if __name__ == "__main__":
    sys.exit(main())
