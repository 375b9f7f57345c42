"""Offline diagnostics of a finetuned policy on its demos: where its chunks go wrong, and whether it reads its inputs.

A closed-loop score near zero says little by itself. On the demos the policy was finetuned on (its first training
demos) and on the validation demos (never trained on), this samples action chunks for fixed windows, with one
fixed noise per window, and reports their squared error in normalised units:

- per action dimension, per position in the chunk, and for the first action (the one executed first);
- beside the data's own second moment per dimension: the error of always predicting the training mean (zero in
  normalised units); a sample from a perfect posterior that knows nothing of the window scores twice the variance;
- with each window's image tokens (and pixels, for a policy with a pixel encoder) replaced by another window's
  (`shuffled_images`) and its instruction replaced
  by another window's (`shuffled_text`): an input the policy ignores leaves the error where it was.

Dimensions the demos never move (constant in the training split, normalised to zero) are left out of the
"live" averages.

    python -m evals.policy_offline --store artifacts [--policy finetune/ID ...] [--windows 256] [--out FILE]
        [--eval.flow_steps N] [--eval.noise X]

The chunks are sampled with the eval's inference knobs (`eval.flow_steps`, 0: the policy's own; `eval.noise`).
"""

from __future__ import annotations

import argparse
import json
import sys

import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Float

from vipra_jax.artifacts import Artifact, ArtifactError, Store
from vipra_jax.config import ConfigError
from vipra_jax.data.chunk_batch import chunk_batch
from vipra_jax.data.demos import demo_files, demo_windows, load_demos
from vipra_jax.data.token_windows import instruction_table
from vipra_jax.loaders.policy import load_policy, sampling_knobs
from vipra_jax.models.action_norm import ActionStats
from vipra_jax.models.batch import Observation
from vipra_jax.store_env import add_store_arg, command_prog, store_from_arg

VARIANTS = ("true", "shuffled_images", "shuffled_text")
TRAIN_DEMOS = 20  # training demos scored (the first ones): enough windows, a fraction of the run's time
SHIFT = 7  # window i of a batch takes window i + SHIFT's images or text: another episode or phase, never itself


def _inputs(store: Store, art: Artifact) -> dict[str, Artifact]:
    return {role: store.find(f"{role}/{aid}") for role, aid in art.inputs.items()}


def shuffled(obs: Observation, part: str) -> Observation:
    """The observation with its image tokens (`part` "images") or its instruction ("text") rolled by SHIFT along the
    batch axis; everything else as it was."""
    roll = lambda x: None if x is None else np.roll(x, SHIFT, axis=0)  # noqa: E731
    if part == "images":  # the tokens, and the pixels where a pixel encoder reads them
        return obs.replace(frames=roll(obs.frames), images=roll(obs.images))
    if part == "text":
        return obs.replace(text=jax.tree.map(roll, obs.text))
    raise ValueError(f"shuffled: part {part!r}; expected 'images' or 'text'")


def chunk_errors(
    store: Store,
    art: Artifact,
    windows: int = 256,
    batch: int = 32,
    seed: int = 0,
    *,
    flow_steps: int = 0,
    noise: float = 1.0,
) -> dict[str, dict[str, Float[np.ndarray, "N H A"]]]:
    """{split: {variant: squared errors [N, H, A]} | {"actions": the normalised targets [N, H, A]}}, the chunks
    sampled with `flow_steps` Euler steps (0: the policy's own) from noise scaled by `noise`."""
    # refused from the manifest, before any weight is read
    head = art.config.get("finetune", {}).get("model", {}).get("head", "fm")
    if head != "fm":
        raise ValueError(
            f"{art.stage}/{art.id}: finetune.model.head {head!r}; the offline diagnostics sample FM chunks"
        )
    policy = load_policy(store, art, flow_steps=flow_steps, noise=noise)
    # what the run trained on and its windows' horizon, as the policy's manifest records them
    num_demos, horizon = int(art.config["finetune"]["num_demos"]), int(art.config["data"]["horizon"])
    inputs = _inputs(store, art)
    train_files, val_files = demo_files(inputs["demos"], num_demos)
    names = train_files[:TRAIN_DEMOS] + val_files
    model = policy.model
    pixels = model.reads_pixels  # `finetune.model.pixel_encoder`: the windows carry their frames
    loaded = load_demos(inputs, names, names if pixels else ())
    table, rows = instruction_table(loaded[2])
    text = policy.text.rows(table)
    stats = ActionStats.from_json(art.file("action_stats.json").read_text())
    sample = jax.jit(lambda m, obs, key: m.sample_actions(key, obs))
    n_train = min(TRAIN_DEMOS, len(train_files))
    splits = {"train": range(n_train), "val": range(n_train, len(names))}
    out = {}
    for split, ids in splits.items():
        ids = list(ids)
        if not ids:
            continue
        w = demo_windows(loaded, names, ids, rows, text, horizon, policy.action.horizon, pixels)
        n = min(windows, len(w)) // batch * batch
        if n == 0:
            raise ValueError(f"{art.stage}/{art.id}: {len(w)} {split} windows, fewer than one batch of {batch}")
        order = np.random.default_rng([seed, 23]).permutation(len(w))[:n]
        errs = {v: [] for v in VARIANTS}
        targets = []
        key = jax.random.PRNGKey(seed)
        for s in range(0, n, batch):
            obs, target = chunk_batch(w, order[s : s + batch], stats, None, future=False)
            key, sub = jax.random.split(key)  # one key for the three variants: the same noise
            for v, o in zip(VARIANTS, (obs, shuffled(obs, "images"), shuffled(obs, "text")), strict=True):
                pred = np.asarray(sample(model, jax.tree.map(jnp.asarray, o), sub))
                errs[v].append((pred - target.chunk) ** 2)
            targets.append(target.chunk)
        out[split] = {v: np.concatenate(e) for v, e in errs.items()} | {"actions": np.concatenate(targets)}
    return out


def summarise(errors: dict[str, dict[str, np.ndarray]]) -> dict:
    """Per split: each variant's MSE (live dims), first-action MSE, per dim, per position; the data's moments."""
    train = errors["train"]["actions"].reshape(-1, errors["train"]["actions"].shape[-1])
    live = [int(d) for d in np.flatnonzero(train.std(0) > 1e-6)]
    out = {"live_dims": live}
    for split, e in errors.items():
        a = e["actions"]
        flat = a.reshape(-1, a.shape[-1])
        s = {
            "windows": int(a.shape[0]),
            "second_moment_per_dim": (flat**2).mean(0).round(4).tolist(),
            "variance_per_dim": flat.var(0).round(4).tolist(),
            "mean_predictor_mse": float((flat[:, live] ** 2).mean()),
        }
        for v in VARIANTS:
            sq = e[v]
            s[v] = {
                "mse": float(sq[..., live].mean()),
                "first_action_mse": float(sq[:, 0][:, live].mean()),
                "mse_per_dim": sq.mean((0, 1)).round(4).tolist(),
                "mse_per_position": sq[..., live].mean((0, 2)).round(4).tolist(),
            }
        out[split] = s
    return out


def table(name: str, summary: dict) -> str:
    lines = [
        f"### {name} (normalised units, live dims {summary['live_dims']})",
        "",
        "| split | windows | mean predictor | true | first action | shuffled images | shuffled text |",
        "|---|---|---|---|---|---|---|",
    ]
    for split in ("train", "val"):
        if split not in summary:
            continue
        s = summary[split]
        lines.append(
            f"| {split} | {s['windows']} | {s['mean_predictor_mse']:.3f} | {s['true']['mse']:.3f} | "
            f"{s['true']['first_action_mse']:.3f} | {s['shuffled_images']['mse']:.3f} | "
            f"{s['shuffled_text']['mse']:.3f} |"
        )
    return "\n".join(lines) + "\n"


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(
        prog=command_prog("python -m evals.policy_offline"),
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    add_store_arg(ap)
    ap.add_argument("--policy", nargs="*", default=None, help="finetune/ID ... (default: the latest of each stage)")
    ap.add_argument("--windows", type=int, default=256, help="windows per split (whole batches of 32)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out", default="", help="write the JSON summaries here")
    ap.epilog = "--eval.flow_steps N (FM Euler steps; 0: the policy's own) and --eval.noise X (FM initial noise)."
    try:
        knobs, rest = sampling_knobs(sys.argv[1:] if argv is None else argv, ap.prog)
    except ConfigError as e:
        print(f"policy_offline: {e}", file=sys.stderr)
        return 2
    args = ap.parse_args(rest)
    result = {}
    try:
        store = store_from_arg(args.store)
        if args.policy:
            arts = [store.find(p) for p in args.policy]
        else:
            arts = [store.latest(s) for s in ("finetune", "finetune_scratch") if store.list(s)]
        if not arts:
            raise ValueError(f"{store.root}: no finetune or finetune_scratch artifact")
        for art in arts:
            name = f"{art.stage}/{art.id}"
            result[name] = summarise(
                chunk_errors(store, art, args.windows, seed=args.seed, flow_steps=knobs.flow_steps, noise=knobs.noise)
            )
            print(table(name, result[name]))
    except (ArtifactError, ValueError) as e:
        print(f"policy_offline: {e}", file=sys.stderr)
        return 2
    if args.out:
        with open(args.out, "w") as f:
            json.dump(result, f, indent=1)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
