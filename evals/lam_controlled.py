"""Controlled latent-action benchmark: does a LAM's code carry the motion, on clips whose motion is known?

    python -m evals.lam_controlled --size 64 --steps 600 [--variants official,chosen] [--out rows.jsonl]

Two families of synthetic clips (uint8, `size`² pixels, `frames` frames, a random background colour and three
static distractor rectangles per clip): a square moving `size // 8` px a step up, down, left or right, or standing
still (label fixed per clip); and a "gripper" (two bars) opening, closing or still. Each variant (a set of
`latent.model` / `latent` config overrides on `--preset`'s LAM) is trained with the project's own LAM code
(model, NSVQ, objective, optimiser; L1 only: no LPIPS, no flow) on training clips and measured on held-out clips
(new positions, colours and distractors):

- code usage, perplexity and perplexity given the transition index (`vipra_jax.models.lam_stats.code_statistics`);
- static agreement: that function's share of codes equal to those of the same clip held still, on the moving clips
  (a still clip agrees with itself by definition), per token and per transition (all codes of a transition equal);
- direction / gripper accuracy: the label of each held-out transition predicted from its code tuple by a table fit on
  the training clips' transitions (the majority label of each tuple; an unseen tuple takes the nearest seen tuple
  by Hamming distance); chance is 0.2 / 0.33;
- mutual information between the code tuple and the motion label (bits, plug-in, held-out transitions of both
  families), and the label's entropy it is bounded by;
- L1 with the true codes, with codes shuffled across transitions, and of copying frame t for frame t+1
  (`lam_stats.decoder_l1s`).

The goal (docs/latent_actions.md): at 64², direction accuracy >= 0.9, static agreement <= 0.2 and shuffled-code L1
>= 1.5x true-code L1. Prints one JSON row per variant (benchmarks/rows.py) and a markdown table.
"""

from __future__ import annotations

import argparse
import datetime
import json
import os
import platform
import subprocess
import time
from collections.abc import Mapping, Sequence
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
from flax import nnx
from jaxtyping import Int, UInt8

from vipra_jax import config as C
from vipra_jax.loaders.lam import build_trained_module
from vipra_jax.models.lam import LatentActionModel
from vipra_jax.models.lam_stats import code_statistics, decoder_l1s
from vipra_jax.models.lpips import LPIPS
from vipra_jax.store_env import command_prog
from vipra_jax.train.lam_objective import flow_config, loss_weights, make_loss_fn, make_post_update
from vipra_jax.train.optim import build_optimizer
from vipra_jax.train.state import init_state, make_train_step

STILL, UP, DOWN, LEFT, RIGHT, OPEN, CLOSE = range(7)
LABELS = ("still", "up", "down", "left", "right", "open", "close")
SQUARE_LABELS = (STILL, UP, DOWN, LEFT, RIGHT)
GRIPPER_LABELS = (STILL, OPEN, CLOSE)
_MOVES = {STILL: (0, 0), UP: (-1, 0), DOWN: (1, 0), LEFT: (0, -1), RIGHT: (0, 1)}  # (dy, dx) per step

# The LAM layouts compared: the official layout (set explicitly: the presets' defaults are not it any more) and each
# change on top of it; "chosen" is the LAM of the cpu and small presets (tiny: the same with MSE; vipra_jax/presets.py).
OFFICIAL: dict[str, object] = {
    "latent.model.time_padding": "zeros",
    "latent.model.quantize_delta": False,
    "latent.model.residual_decoder": False,
    "latent.model.decoder_context": "clip",
    "latent.pixel_loss": "l1",
    "latent.changed_pixel_weight": 0.0,
}
_POSITION_FREE = {"latent.model.time_padding": "none", "latent.model.quantize_delta": True}
_RESIDUAL = {"latent.model.residual_decoder": True}
_PREVIOUS = {"latent.model.decoder_context": "previous"}
_MSE = {"latent.pixel_loss": "mse"}
_BERHU = {"latent.pixel_loss": "berhu"}
VARIANTS: dict[str, dict[str, object]] = {
    "official": OFFICIAL,
    "previous": {**OFFICIAL, **_PREVIOUS},
    "position_free": {**OFFICIAL, **_POSITION_FREE},
    "residual": {**OFFICIAL, **_RESIDUAL},
    "mse": {**OFFICIAL, **_MSE},
    "position_free+residual": {**OFFICIAL, **_POSITION_FREE, **_RESIDUAL},
    "position_free+residual+previous": {**OFFICIAL, **_POSITION_FREE, **_RESIDUAL, **_PREVIOUS},
    "position_free+residual+previous+mse": {**OFFICIAL, **_POSITION_FREE, **_RESIDUAL, **_PREVIOUS, **_MSE},
    "chosen": {**OFFICIAL, **_POSITION_FREE, **_RESIDUAL, **_PREVIOUS, **_BERHU},
}
GOAL = {"direction_accuracy": 0.9, "static_agreement": 0.2, "shuffled_l1_ratio": 1.5}


# ------------------------------------------------------------------------------------------- clips


def _scene(rng: np.random.Generator, frames: int, size: int) -> np.ndarray:
    """A static background colour with three distractor rectangles, repeated over `frames`."""
    img = np.empty((size, size, 3), np.uint8)
    img[:] = rng.integers(20, 110, 3)
    for _ in range(3):
        h, w = rng.integers(size // 8, size // 3, 2)
        y, x = rng.integers(0, size - h), rng.integers(0, size - w)
        img[y : y + h, x : x + w] = rng.integers(0, 256, 3)
    return np.repeat(img[None], frames, 0)


def square_clips(n: int, frames: int, size: int, seed: int) -> tuple[UInt8[np.ndarray, "n T S S 3"], np.ndarray]:
    """(clips, label per clip): a `size // 5` px square moving `size // 8` px a step (or still) over a static scene."""
    rng = np.random.default_rng([seed, 1])
    side, step = size // 5, size // 8
    travel = step * (frames - 1)
    clips = np.empty((n, frames, size, size, 3), np.uint8)
    labels = rng.choice(SQUARE_LABELS, n)
    for i in range(n):
        clips[i] = _scene(rng, frames, size)
        dy, dx = _MOVES[int(labels[i])]
        # the start keeps the whole path inside the frame
        y0 = rng.integers(travel if dy < 0 else 0, size - side - (travel if dy > 0 else 0) + 1)
        x0 = rng.integers(travel if dx < 0 else 0, size - side - (travel if dx > 0 else 0) + 1)
        colour = rng.integers(140, 256, 3)
        for t in range(frames):
            y, x = y0 + dy * step * t, x0 + dx * step * t
            clips[i, t, y : y + side, x : x + side] = colour
    return clips, labels


def gripper_clips(n: int, frames: int, size: int, seed: int) -> tuple[UInt8[np.ndarray, "n T S S 3"], np.ndarray]:
    """(clips, label per clip): two vertical bars whose gap opens or closes by `size // 16` px a side a step, or
    stays, over a static scene; nothing else moves."""
    rng = np.random.default_rng([seed, 2])
    bar_w, bar_h, step = max(size // 16, 2), size // 3, max(size // 16, 1)
    clips = np.empty((n, frames, size, size, 3), np.uint8)
    labels = rng.choice(GRIPPER_LABELS, n)
    g_min, g_max = step, step * (frames + 1)
    for i in range(n):
        clips[i] = _scene(rng, frames, size)
        sign = {STILL: 0, OPEN: 1, CLOSE: -1}[int(labels[i])]
        g0 = g_min if sign > 0 else g_max if sign < 0 else rng.integers(g_min, g_max + 1)
        half_span = g_max + bar_w
        cx = rng.integers(half_span, size - half_span)
        y = rng.integers(0, size - bar_h)
        colour = rng.integers(140, 256, 3)
        for t in range(frames):
            g = g0 + sign * step * t
            clips[i, t, y : y + bar_h, cx - g - bar_w : cx - g] = colour
            clips[i, t, y : y + bar_h, cx + g : cx + g + bar_w] = colour
    return clips, labels


def dataset(n: int, frames: int, size: int, seed: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(clips, label per clip, family per clip: 0 square, 1 gripper): two thirds squares, one third grippers."""
    ns = (2 * n) // 3
    sq, sl = square_clips(ns, frames, size, seed)
    gr, gl = gripper_clips(n - ns, frames, size, seed)
    return np.concatenate([sq, gr]), np.concatenate([sl, gl]), np.repeat([0, 1], [ns, n - ns])


# ------------------------------------------------------------------------------------------- measures


def fit_code_table(codes: Int[np.ndarray, "N C"], labels: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(seen tuples [U, C], majority label of each [U], count of each [U]) from training transitions."""
    tuples, inverse = np.unique(codes, axis=0, return_inverse=True)
    inverse = inverse.reshape(-1)
    votes = np.zeros((len(tuples), len(LABELS)), np.int64)
    np.add.at(votes, (inverse, labels), 1)
    return tuples, votes.argmax(1), votes.sum(1)


def predict_code_table(table, codes: Int[np.ndarray, "N C"]) -> np.ndarray:
    """Each tuple's label from the nearest seen tuple (Hamming distance; ties to the more frequent tuple)."""
    tuples, label, count = table
    dist = (codes[:, None, :] != tuples[None]).sum(-1)  # [N, U]
    score = dist * (count.max() + 1) - count[None]  # nearest first, then the most frequent
    return label[score.argmin(1)]


def mutual_information_bits(codes: Int[np.ndarray, "N C"], labels: np.ndarray) -> tuple[float, float]:
    """(I(code tuple; label), H(label)) in bits, plug-in estimates."""
    _, cid = np.unique(codes, axis=0, return_inverse=True)
    cid = cid.reshape(-1)
    joint = np.zeros((cid.max() + 1, len(LABELS)))
    np.add.at(joint, (cid, labels), 1)
    p = joint / joint.sum()
    pc, pl = p.sum(1, keepdims=True), p.sum(0, keepdims=True)
    nz = p > 0
    mi = float((p[nz] * np.log2(p[nz] / (pc @ pl)[nz])).sum())
    pl = pl[pl > 0]
    return mi, float(-(pl * np.log2(pl)).sum())


@jax.jit
def _infer_uint8(model: LatentActionModel, clips: jax.Array) -> jax.Array:
    return model.infer_codes(clips.astype(jnp.float32) / 255)


def transition_codes(model: LatentActionModel, clips: np.ndarray, batch: int = 64) -> Int[np.ndarray, "B T1 C"]:
    """Hard codes of `clips`, `batch` clips a call: the last batch is padded with copies of its last clip (a clip's
    codes are its own), so one compiled program serves every number of clips."""
    out = []
    for i in range(0, len(clips), batch):
        part = clips[i : i + batch]
        padded = np.concatenate([part, np.repeat(part[-1:], batch - len(part), axis=0)])
        out.append(np.asarray(_infer_uint8(model, jnp.asarray(padded)))[: len(part)])
    return np.concatenate(out)


def evaluate(model: LatentActionModel, train: tuple, held: tuple, seed: int = 0) -> dict[str, float | int | list]:
    """The benchmark's measures of a trained `model` (see the module docstring)."""
    (tr_clips, tr_labels, tr_family), (he_clips, he_labels, he_family) = train, held
    t1 = he_clips.shape[1] - 1
    tr_codes, he_codes = transition_codes(model, tr_clips), transition_codes(model, he_clips)
    flat = lambda codes: codes.reshape(-1, codes.shape[-1])  # noqa: E731
    per_transition = lambda x: np.repeat(x, t1)  # noqa: E731
    tr_lab, he_lab = per_transition(tr_labels), per_transition(he_labels)
    tr_fam, he_fam = per_transition(tr_family), per_transition(he_family)
    accuracy = {}
    for name, fam in (("direction_accuracy", 0), ("gripper_accuracy", 1)):
        table = fit_code_table(flat(tr_codes)[tr_fam == fam], tr_lab[tr_fam == fam])
        pred = predict_code_table(table, flat(he_codes)[he_fam == fam])
        accuracy[name] = float((pred == he_lab[he_fam == fam]).mean())
    mi, h = mutual_information_bits(flat(he_codes), he_lab)
    stats = code_statistics(model, he_clips)
    moving = he_labels != STILL
    moving_stats = code_statistics(model, he_clips[moving])
    still_codes = transition_codes(model, np.repeat(he_clips[moving][:, :1], he_clips.shape[1], axis=1))
    l1s = decoder_l1s(model, he_clips, seed)
    return {
        "unique_codes": stats["unique_codes"],
        "counts": stats["counts"],
        "codebook_size": model.shape.codebook_size,
        "perplexity": round(stats["perplexity"], 4),
        "perplexity_given_transition": stats["perplexity_given_transition"],
        "static_agreement": moving_stats["static_agreement"],
        "static_agreement_transition": round(float((he_codes[moving] == still_codes).all(-1).mean()), 4),
        **{k: round(v, 4) for k, v in accuracy.items()},
        "mutual_information_bits": round(mi, 4),
        "label_entropy_bits": round(h, 4),
        **{k: round(v, 6) for k, v in l1s.items()},
    }


def passes(row: Mapping) -> bool:
    return (
        row["direction_accuracy"] >= GOAL["direction_accuracy"]
        and row["static_agreement"] <= GOAL["static_agreement"]
        and row["shuffled_l1_ratio"] >= GOAL["shuffled_l1_ratio"]
    )


# ------------------------------------------------------------------------------------------- training


def bench_config(preset: str, size: int, steps: int, overrides: Mapping[str, object], batch_size: int = 16) -> C.Config:
    """`preset`'s LAM at `size`² on 4-frame clips, L1 only, the code-restart schedule ending at 90 % of `steps`."""
    base = {
        "latent.run.batch_size": batch_size,
        "data.image_size": size,
        "latent.frames": 4,
        "latent.frame_stride": 1,
        "latent.lpips_weight": 0.0,
        "latent.flow_weight": 0.0,
        "latent.run.steps": steps,
        "latent.max_codebook_update_step": max(int(0.9 * steps), 2),
    }
    return C.override(C.preset(preset), {**base, **overrides})


def train_lam(
    cfg: C.Config,
    clips: UInt8[np.ndarray, "N T S S 3"],
    seed: int,
    labelled: tuple[np.ndarray, np.ndarray] | None = None,
) -> tuple[LatentActionModel, dict[str, float]]:
    """The `latent` stage's training step (same model, loss, optimiser and NSVQ bookkeeping) on `clips`.

    With `latent.action_weight` > 0, `labelled` is (clips uint8 [L, T, S, S, 3], normalised actions [L, T-1, A]):
    every step adds `latent.action_batch_size` of them to the batch, as the stage does with its demos, and the
    returned model is the `SupervisedLAM` (its `.lam` the LAM)."""
    c = cfg.latent
    if (c.action_weight > 0) != (labelled is not None):
        raise ValueError(f"latent.action_weight {c.action_weight}: labelled clips are needed exactly when it is > 0")
    model = build_trained_module(cfg, seed, labelled[1].shape[-1] if labelled is not None else 0)
    tx = build_optimizer(c.optim, nnx.state(model, nnx.Param))
    graphdef, state = init_state(model, tx, seed)
    lpips_graphdef, lpips_state = nnx.split(LPIPS(c.lpips_net)) if c.lpips_weight > 0 else (None, None)
    step = jax.jit(
        make_train_step(
            graphdef,
            tx,
            make_loss_fn(loss_weights(cfg), flow_config(cfg), lpips_graphdef, c.action_weight),
            make_post_update(c.discard_threshold, c.max_codebook_update_step, c.code_restart),
        )
    )
    rng = np.random.default_rng([seed, 3])
    metrics = {}
    for _ in range(c.run.steps):
        batch = {"frames": clips[rng.choice(len(clips), c.run.batch_size, replace=False)]}
        if labelled is not None:
            pick = rng.choice(len(labelled[0]), c.action_batch_size, replace=len(labelled[0]) < c.action_batch_size)
            batch = {"frames": np.concatenate([batch["frames"], labelled[0][pick]]), "actions": labelled[1][pick]}
        state, metrics = step(state, jax.tree.map(jnp.asarray, batch), lpips_state)
    model = nnx.merge(graphdef, state.params, state.buffers)
    keep = ("loss", "l1", "action_loss")
    return model, {k: float(np.asarray(v)) for k, v in metrics.items() if k in keep}


def run_variant(
    name: str,
    overrides: Mapping[str, object],
    *,
    preset: str,
    size: int,
    steps: int,
    train_clips: int,
    held_clips: int,
    seed: int,
    batch_size: int = 16,
) -> dict:
    cfg = bench_config(preset, size, steps, overrides, batch_size)
    frames = cfg.latent.frames
    train = dataset(train_clips, frames, size, seed)
    held = dataset(held_clips, frames, size, seed + 1000)
    t0 = time.perf_counter()
    model, last = train_lam(cfg, train[0], seed)
    train_s = time.perf_counter() - t0
    row = {
        "bench": "lam_controlled",
        "variant": name,
        "overrides": {k: v for k, v in overrides.items()},
        "preset": preset,
        "size": size,
        "steps": steps,
        "batch_size": cfg.latent.run.batch_size,
        "seed": seed,
        "train_l1": round(last.get("l1", float("nan")), 6),
        **evaluate(model, train, held, seed),
        "train_s": round(train_s, 1),
    }
    row["static_share"] = round(row["static_l1"] / max(row["l1"], 1e-12), 4)
    row["passes_goal"] = passes(row)
    return row


# ------------------------------------------------------------------------------------------- report


TABLE_COLUMNS = (
    ("variant", "variant", "{}"),
    ("codes", "unique_codes", "{}"),
    ("perplexity", "perplexity", "{:.2f}"),
    ("ppl given t", "perplexity_given_transition", "{:.2f}"),
    ("static agr.", "static_agreement", "{:.2f}"),
    ("static agr. (transition)", "static_agreement_transition", "{:.2f}"),
    ("direction acc.", "direction_accuracy", "{:.2f}"),
    ("gripper acc.", "gripper_accuracy", "{:.2f}"),
    ("MI bits", "mutual_information_bits", "{:.2f}"),
    ("L1", "l1", "{:.4f}"),
    ("shuffled / true L1", "shuffled_l1_ratio", "{:.2f}"),
    ("L1 / copy-L1", "l1_over_copy", "{:.2f}"),
    ("static-pixel L1 / L1", "static_share", "{:.2f}"),
    ("goal", "passes_goal", "{}"),
)


def markdown_table(rows: Sequence[Mapping]) -> str:
    head = "| " + " | ".join(c for c, _, _ in TABLE_COLUMNS) + " |"
    rule = "|" + "|".join("---" for _ in TABLE_COLUMNS) + "|"
    body = [
        "| "
        + " | ".join(
            ("pass" if r[k] else "fail") if k == "passes_goal" else f.format(r[k]) for _, k, f in TABLE_COLUMNS
        )
        + " |"
        for r in rows
    ]
    return "\n".join([head, rule, *body])


def emit(row: Mapping, out: str | None) -> None:
    """Print one JSON row and append it to `out` (the benchmarks/results/*.jsonl format, benchmarks/rows.py)."""
    print(json.dumps(row))
    if out:
        with open(out, "a") as f:
            f.write(json.dumps(row) + "\n")


def _commit() -> str:
    try:
        out = subprocess.run(["git", "rev-parse", "--short", "HEAD"], capture_output=True, text=True, check=True)
        return out.stdout.strip()
    except (OSError, subprocess.CalledProcessError):
        return "unknown"


def _parse_variant(text: str) -> tuple[str, dict[str, object]]:
    """'name' (a built-in variant) or 'name:key=value,key=value' (overrides on the official layout)."""
    name, _, spec = text.partition(":")
    if not spec:
        if name not in VARIANTS:
            raise SystemExit(f"--variants: unknown variant {name!r}; built in: {', '.join(VARIANTS)}")
        return name, VARIANTS[name]
    pairs = [p.partition("=") for p in spec.split(",")]
    if any(not sep for _, sep, _ in pairs):
        raise SystemExit(f"--variants: {text!r}: expected name:key=value,key=value")
    return name, {**OFFICIAL, **{k: v for k, _, v in pairs}}


def main(argv: Sequence[str] | None = None) -> int:
    ap = argparse.ArgumentParser(
        prog=command_prog("python -m evals.lam_controlled"), description=__doc__.split("\n")[0]
    )
    ap.add_argument("--preset", default="tiny", help="whose LAM (model and optimiser) to train")
    ap.add_argument("--size", type=int, default=64, help="frame side in pixels (32 or 64)")
    ap.add_argument("--steps", type=int, default=600)
    ap.add_argument("--train-clips", type=int, default=768)
    ap.add_argument("--held-clips", type=int, default=192)
    ap.add_argument("--batch", type=int, default=16)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument(
        "--variants",
        default=",".join(VARIANTS),
        help="built-in names, or name:key=value,key=value (';'-separated when a spec has commas)",
    )
    ap.add_argument("--out", default=None, help="append the JSON rows to this file")
    ap.add_argument("--table", type=Path, default=None, help="write the markdown table here")
    args = ap.parse_args(argv)
    specs = args.variants.split(";") if ";" in args.variants or ":" in args.variants else args.variants.split(",")
    variants = [_parse_variant(s) for s in specs]
    stamp = {
        "date": datetime.datetime.now(datetime.UTC).strftime("%Y-%m-%d %H:%M UTC"),
        "commit": _commit(),
        "machine": f"{platform.machine()} {os.cpu_count()} cores, {jax.devices()[0].platform}",
        "jax": jax.__version__,
    }
    rows = []
    for name, overrides in variants:
        row = {
            **run_variant(
                name,
                overrides,
                preset=args.preset,
                size=args.size,
                steps=args.steps,
                train_clips=args.train_clips,
                held_clips=args.held_clips,
                seed=args.seed,
                batch_size=args.batch,
            ),
            **stamp,
        }
        emit(row, args.out)
        rows.append(row)
    table = markdown_table(rows)
    print(table)
    if args.table:
        args.table.write_text(table + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
