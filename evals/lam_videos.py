"""The LAM's decoder on real robot videos, quickly: where does its L1 lose to copying frame t?

    python -m evals.lam_videos EPISODES_DIR --preset cpu --steps 300 [--set latent.pixel_loss=berhu ...]

Trains `--preset`'s LAM with the `latent` stage's own step (model, NSVQ, objective with the preset's LPIPS and flow
terms unless `--set` changes them, optimiser) on clips of the episodes in EPISODES_DIR (a `videos` or `demos`
artifact's `episodes/`; every `latent.holdout_every`-th episode held out, as the stage does) and reports, on up to
256 held-out clips, the stage's decoder measures (`lam_stats.decoder_l1s`: L1, copy-L1, shuffled / true, and the
split of the L1 into the pixels that do not change, where the copy is exact, and those that do) and the static
agreement (`code_statistics`); where the episodes record actions (a `demos` artifact), ridge probes from the
held-out transitions' hard codes and continuous latents to their actions (`code_probe_mse`, `latent_probe_mse`; 1.0
= the mean), against a random-init LAM's. With `--set latent.action_weight=W` (and `latent.action_demos=F`) the
LAM trains with action supervision on clips of a fraction F of the training episodes, as the stage does with its
`demos` input (the probes still read the codes of all training clips and score on held-out episodes). It is the
controlled benchmark's training loop on the project's own frames: the
benchmark (evals/lam_controlled.py) says whether the codes carry known motion, this says what the decoder does with
the static scene of a real video. One JSON row per run.
"""

from __future__ import annotations

import argparse
import datetime
import json
import time
from collections.abc import Sequence
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from evals.lam_controlled import _commit, train_lam
from evals.latent_analysis import code_features, selected_ridge_probe
from vipra_jax import config as C
from vipra_jax.data import episode_paths, read_episodes
from vipra_jax.data.clips import ClipDataset, LabelledClips
from vipra_jax.data.episode import holdout_split
from vipra_jax.loaders.lam import build_lam
from vipra_jax.models.action_norm import ActionStats
from vipra_jax.models.lam_stats import code_statistics, decoder_l1s
from vipra_jax.store_env import command_prog

EVAL_CLIPS = 256
LABELLED_ORDER_SALT = 13  # the stage's seeded order of the demos' training episodes (stages/latent.py)


def video_clips(
    episodes_dir: Path, cfg: C.Config, seed: int, n_train: int
) -> tuple[np.ndarray, np.ndarray, dict | None]:
    """(up to `n_train` training clips, held-out clips, actions or None) as uint8 [N, T, H, W, 3]: the stage's
    holdout split and clip layout, a seeded sample of each. Where the episodes record actions, `actions` holds each
    clip's per-transition action (`gap_actions`: the sum over the frame stride) for the training and held-out clips
    ("train", "held"), and the labelled clips of action supervision: clips of the first `latent.action_demos` of the
    training episodes in the stage's seeded order ("labelled": (clips, raw actions), "labelled_episodes")."""
    c = cfg.latent
    paths = episode_paths(episodes_dir)
    if len(paths) < 2:
        raise SystemExit(f"{episodes_dir}: {len(paths)} episode files; expected at least 2 (one is held out)")
    episodes = read_episodes(paths)
    train_ids, held_ids = holdout_split(len(paths), c.holdout_every)
    has_actions = all(ep.actions is not None for ep in episodes)
    kind = LabelledClips if has_actions else ClipDataset
    train = kind([episodes[i] for i in train_ids], c.frames, c.frame_stride)
    held = kind([episodes[i] for i in held_ids], c.frames, c.frame_stride)
    if train.image_hw != (cfg.data.image_size,) * 2:
        raise SystemExit(
            f"{episodes_dir}: frames are {train.image_hw}, the preset's data.image_size is {cfg.data.image_size}"
        )
    if c.action_weight > 0 and not has_actions:
        raise SystemExit(f"{episodes_dir}: latent.action_weight {c.action_weight} needs episodes with actions")
    rng = np.random.default_rng([seed, 7])
    ids = lambda d, n: rng.permutation(len(d))[:n]  # noqa: E731
    tr_ids, he_ids = ids(train, n_train), ids(held, EVAL_CLIPS)
    clips = lambda d, sel: np.stack([d.clip(int(i)) for i in sel])  # noqa: E731
    if not has_actions:
        return clips(train, tr_ids), clips(held, he_ids), None
    acts = lambda d, sel: np.stack([d.actions(int(i)) for i in sel])  # noqa: E731
    actions = {"train": acts(train, tr_ids), "held": acts(held, he_ids), "labelled": None}
    if c.action_weight > 0:
        order = np.random.default_rng([seed, LABELLED_ORDER_SALT]).permutation(len(train_ids))
        chosen = sorted(train_ids[i] for i in order[: max(1, round(c.action_demos * len(train_ids)))])
        lab = LabelledClips([episodes[i] for i in chosen], c.frames, c.frame_stride)
        sel = ids(lab, n_train)
        actions["labelled"] = (clips(lab, sel), acts(lab, sel))
        actions["labelled_episodes"] = len(chosen)
    return clips(train, tr_ids), clips(held, he_ids), actions


def code_probes(model, train_clips, train_actions, held_clips, held_actions) -> dict:
    """Ridge probes (evals/latent_analysis.py) from each transition's hard codes (one-hot per token position) and
    from its continuous latent to its action (z-scored; 1.0 = predicting the training mean), fit on the training
    clips and scored on the held-out ones."""
    k = model.shape.codebook_size

    def feats(clips):
        z, ids = [], []
        for i in range(0, len(clips), 64):
            zi, ii = _encode(model, jnp.asarray(clips[i : i + 64], jnp.float32) / 255)
            z.append(np.asarray(zi).reshape(-1, int(np.prod(zi.shape[2:]))))
            ids.append(np.asarray(ii).reshape(-1, ii.shape[-1]))
        return np.concatenate(z).astype(np.float64), code_features(np.concatenate(ids), k)

    (z_tr, c_tr), (z_he, c_he) = feats(train_clips), feats(held_clips)
    y_tr = train_actions.reshape(-1, train_actions.shape[-1]).astype(np.float64)
    y_he = held_actions.reshape(-1, held_actions.shape[-1]).astype(np.float64)
    return {
        "code_probe_mse": round(selected_ridge_probe(c_tr, y_tr, c_he, y_he)["test_mse"], 4),
        "latent_probe_mse": round(selected_ridge_probe(z_tr, y_tr, z_he, y_he)["test_mse"], 4),
    }


@jax.jit
def _encode(model, frames):
    return model.encode(frames), model.infer_codes(frames)


def main(argv: Sequence[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog=command_prog("python -m evals.lam_videos"), description=__doc__.split("\n")[0])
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
    train, held, actions = video_clips(args.episodes, cfg, args.seed, args.train_clips)
    labelled, supervision = None, {}
    if actions is not None and actions["labelled"] is not None:
        lab_clips, lab_actions = actions["labelled"]
        norm = ActionStats.fit(lab_actions.reshape(-1, lab_actions.shape[-1]))
        labelled = (lab_clips, norm.normalize(lab_actions))
        supervision = {"labelled_episodes": actions["labelled_episodes"], "labelled_clips": len(lab_clips)}
    t0 = time.perf_counter()
    model, last = train_lam(cfg, train, args.seed, labelled)
    train_s = time.perf_counter() - t0
    if labelled is not None:
        supervision["train_action_loss"] = round(last["action_loss"], 5)
        model = model.lam
    l1s = decoder_l1s(model, held, args.seed)
    stats = code_statistics(model, held)
    probes = {}
    if actions is not None:
        probes = code_probes(model, train, actions["train"], held, actions["held"])
        random_init = code_probes(build_lam(cfg, args.seed + 1), train, actions["train"], held, actions["held"])
        probes.update({f"random_init_{k}": v for k, v in random_init.items()})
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
        "perplexity_given_transition": stats["perplexity_given_transition"],
        **supervision,
        **probes,
        "frame_stride": cfg.latent.frame_stride,
        "train_s": round(train_s, 1),
        "date": datetime.datetime.now(datetime.UTC).strftime("%Y-%m-%d %H:%M UTC"),
        "commit": _commit(),
    }
    print(json.dumps(row))
    if args.out:
        with open(args.out, "a") as f:
            f.write(json.dumps(row) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
