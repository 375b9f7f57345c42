"""How many of a frame's image tokens finetune augmentation changes, against how many the scene's motion changes.

    python benchmarks/augment_tokens.py [--store DIR] [--demos ID] [--tokenizer ID] [--pairs 512] [--seed 0]
        [--out rows.jsonl]

With `finetune.augment` the finetune step tokenises the augmented frames t-1 and t with the frozen tokenizer, which
was trained on un-augmented video frames. A token policy reads those tokens; whether they still describe the scene
depends on how far the augmentation moves them. For `--pairs` consecutive frame pairs of a demos artifact's training
demos (`augment_motion.frame_pairs`) this prints, per augmentation (the step's own `data.augment` code):
- `frame`: the fraction of frame t's tokens that differ from the un-augmented frame's tokens;
- `pair, each` / `pair, together`: the fraction of tokens that differ between the augmented frames t-1 and t, the
  two frames drawn on their own or with one draw (`finetune.augment_frames`).
The row `none` gives the motion's own share (the un-augmented pair), the scale the others are read against.
"""

from __future__ import annotations

import dataclasses
import sys

import jax
import jax.numpy as jnp
import numpy as np
from augment_motion import append_rows, frame_pairs, pair_args  # benchmarks/ is on sys.path as a script
from jax import Array
from jaxtyping import Float, Int

from vipra_jax.artifacts import ArtifactError
from vipra_jax.data.augment import AugmentConfig, augment_with_keys, shift_with_keys
from vipra_jax.loaders.tokenizer import load_tokenizer
from vipra_jax.store_env import store_from_arg
from vipra_jax.train.finetune_objective import augment_keys

# (name, what: an AugmentConfig or a shift in px, or None for no augmentation)
WAYS = (
    ("none", None),
    ("crop (0.9 area)", dataclasses.replace(AugmentConfig(), colour_p=0.0)),
    ("colour jitter", dataclasses.replace(AugmentConfig(), crop_area=1.0)),
    ("crop + colour (finetune.augment)", AugmentConfig()),
    ("shift 1 px", 1),
    ("shift 2 px", 2),
    ("shift 4 px (augment_style shift)", 4),
)
CHUNK = 128  # frames tokenised a call


def augment(keys, x: Float[Array, "N H W 3"], what) -> Float[Array, "N H W 3"]:
    if what is None:
        return x
    return shift_with_keys(keys, x, what) if isinstance(what, int) else augment_with_keys(keys, x, what)


def tokens_of(tokenize, x: np.ndarray) -> Int[np.ndarray, "N T"]:
    """Token ids [N, tokens a frame] of frames x [N, H, W, 3] in [0, 1], CHUNK frames a call."""
    out = [np.asarray(tokenize(jnp.asarray(x[i : i + CHUNK]))) for i in range(0, len(x), CHUNK)]
    return np.concatenate(out).reshape(len(x), -1)


def measure(tokenize, pairs: np.ndarray, seed: int = 0) -> list[dict]:
    """One row per way of augmenting: the shares of changed tokens (see the module docstring)."""
    x = pairs.astype(np.float32) / 255.0
    n = len(x)
    flat = jnp.asarray(x.reshape(n * 2, *x.shape[2:]))
    plain = tokens_of(tokenize, np.asarray(flat)).reshape(n, 2, -1)
    rows = []
    for i, (name, what) in enumerate(WAYS):
        key = jax.random.fold_in(jax.random.key(seed), i)
        pair = {}
        for frames in ("each", "together"):
            aug = np.asarray(augment(augment_keys(key, n, False, frames), flat, what))
            pair[frames] = tokens_of(tokenize, aug).reshape(n, 2, -1)
        rows.append(
            {
                "augment": name,
                "frame_changed": float((pair["each"][:, 1] != plain[:, 1]).mean()),
                "pair_changed_each": float((pair["each"][:, 1] != pair["each"][:, 0]).mean()),
                "pair_changed_together": float((pair["together"][:, 1] != pair["together"][:, 0]).mean()),
                "tokens_per_frame": int(plain.shape[-1]),
                "pairs": int(n),
            }
        )
    return rows


def table(rows: list[dict]) -> str:
    lines = ["| augmentation | frame | pair, each | pair, together |", "|---|---|---|---|"]
    for r in rows:
        cells = [f"{100 * r[k]:.1f} %" for k in ("frame_changed", "pair_changed_each", "pair_changed_together")]
        lines.append(f"| {r['augment']} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def _tokenizer_arg(ap) -> None:
    ap.add_argument("--tokenizer", default=None, help="a tokenizer artifact id (prefix); default: the store's latest")


def main(argv: list[str] | None = None) -> int:
    args = pair_args(__doc__, argv, _tokenizer_arg)
    store = store_from_arg(args.store)
    try:
        demos = store.find(f"demos/{args.demos}") if args.demos else store.latest("demos")
        tok_art = store.find(f"tokenizer/{args.tokenizer}") if args.tokenizer else store.latest("tokenizer")
        tokenize = jax.jit(load_tokenizer(tok_art).tokenize)
        rows = measure(tokenize, frame_pairs(demos, args.pairs, args.seed), args.seed)
    except ArtifactError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    for r in rows:
        r.update(demos=demos.id, tokenizer=tok_art.id)
    head = f"demos/{demos.id}, tokenizer/{tok_art.id}: {rows[0]['pairs']} frame pairs"
    print(f"{head}, {rows[0]['tokens_per_frame']} tokens a frame")
    print(table(rows))
    append_rows(args.out, rows)
    return 0


if __name__ == "__main__":
    sys.exit(main())
