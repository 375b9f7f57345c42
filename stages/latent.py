"""latent: train the latent action model on the `videos` artifact, then label episode datasets with latent chunks.

Builds three artifacts, in order, from one config and seed:
- `latent`: LAM weights (`params.npz`, every variable incl. the codebook and usage counts), its shape
  (`lam.json`), the training log (`metrics.jsonl`) and code statistics on a fixed evaluation set (`codes.json`,
  with the decoder's true-code, shuffled-code and copy L1 under `decoder`: the gates of docs/latent_actions.md).
- `labels` (videos) and `demo_labels` (demos): for every step t of every episode, the codes of transitions
  t -> t+1 ... t+13 -> t+14, read from a 16-frame window [t-1 .. t+14] clamped to the episode, exactly like the
  official labeller (docs/sources.md §1): `labels.npz` maps each episode file to uint8 [T, 14, C].
Usage:
    python -m stages.latent --preset tiny --seed 0
"""

from __future__ import annotations

import dataclasses
import functools
import io
import json
import sys
from collections import deque
from collections.abc import Mapping
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
from flax import nnx
from jaxtyping import Float

from stages.runner import Payload, Stage
from stages.runner import main as runner_main
from vipra_jax.artifacts import Artifact
from vipra_jax.config import Config, ConfigError
from vipra_jax.data import episode_paths, read_episodes
from vipra_jax.data.clips import ClipDataset, LabelledClips, MixtureClips, Prefetcher, StreamingClips
from vipra_jax.data.episode import EpisodeError, holdout_split
from vipra_jax.data.mcap_io import iter_episodes
from vipra_jax.loaders.lam import ACTION_HEAD_SEED, build_trained_module, lam_shape, load_lam
from vipra_jax.models import nsvq
from vipra_jax.models.action_norm import STD_FLOOR, ActionStats
from vipra_jax.models.lam import LatentActionModel
from vipra_jax.models.lam_action_head import SupervisedLAM
from vipra_jax.models.lam_stats import code_statistics, decoder_l1s
from vipra_jax.models.lpips import LPIPS
from vipra_jax.models.vit import load_dinov2
from vipra_jax.train.lam_objective import flow_config, loss_weights, lr_multipliers, make_loss_fn, make_post_update
from vipra_jax.train.params_io import state_to_npz
from vipra_jax.train.run import train_model

# 2: held-out code statistics, restart pool, collapse gate; 3: motion-blindness in the gate; 4: the decoder gate
# (true-code, shuffled-code and copy L1 in codes.json and the manifest)
SCHEMA_VERSION = 4
# 2: held-out code statistics, restart pool, collapse gate; 3: the manifest's metrics name the codebook size (the
# labels' alphabet), which pretraining reads now that labelling's id holds no LAM config
LABEL_SCHEMA_VERSION = 3
HISTORY = 1  # H_P: frames before t in a labelling window (official)
EVAL_CLIPS = 64  # fixed clips whose hard codes give the artifact's code statistics


def load_videos(art: Artifact) -> list:
    return read_episodes(episode_paths(art.path / "episodes"))


SOURCES = ("videos", "videos_2", "videos_3")  # the corpus: one videos artifact, or a weighted mixture


def corpus(
    cfg: Config, inputs: Mapping[str, Artifact]
) -> tuple[ClipDataset | MixtureClips, ClipDataset | MixtureClips | None, list[dict]]:
    """(training clips, held-out clips or None, per source (role, artifact, episodes, clips, weight)).

    Every `latent.holdout_every`-th episode of each source is held out of training; the code statistics and the
    collapse gate are measured on those clips, so a model that memorised its training clips cannot pass them.
    """
    c = cfg.latent
    roles = [r for r in SOURCES if r in inputs]
    parts, held = {}, {}
    for r in roles:
        paths = episode_paths(inputs[r].path / "episodes")
        train_ids, held_ids = holdout_split(len(paths), c.holdout_every)
        if c.runtime.stream:  # clips decoded from the files on demand: memory holds the index and a few batches
            parts[r] = StreamingClips([paths[i] for i in train_ids], c.frames, c.frame_stride)
            if held_ids:
                held[r] = StreamingClips([paths[i] for i in held_ids], c.frames, c.frame_stride)
        else:
            episodes = read_episodes(paths)
            parts[r] = ClipDataset([episodes[i] for i in train_ids], c.frames, c.frame_stride)
            if held_ids:
                held[r] = ClipDataset([episodes[i] for i in held_ids], c.frames, c.frame_stride)
    for r, d in parts.items():
        if d.image_hw != (cfg.data.image_size,) * 2:
            raise ConfigError(
                f"data.image_size: {cfg.data.image_size}, but --input {r}={inputs[r].id} has {d.image_hw} frames"
            )
    if c.mix_weights and len(c.mix_weights) != len(roles):
        raise ConfigError(f"latent.mix_weights: {len(c.mix_weights)} weights for the inputs {roles}")
    weights = list(c.mix_weights) or [len(parts[r]) for r in roles]
    data = parts[roles[0]] if len(roles) == 1 else MixtureClips([parts[r] for r in roles], weights)
    held_roles = [r for r in roles if r in held and len(held[r])]
    heldout = None
    if len(held_roles) == 1:
        heldout = held[held_roles[0]]
    elif held_roles:
        heldout = MixtureClips([held[r] for r in held_roles], [len(held[r]) for r in held_roles])
    total = float(sum(weights))
    info = [
        {
            "role": r,
            "artifact": inputs[r].id,
            "episodes": parts[r].num_episodes,
            "heldout_episodes": held[r].num_episodes if r in held else 0,
            "clips": len(parts[r]),
            "weight": w / total,
        }
        for r, w in zip(roles, weights, strict=True)
    ]
    return data, heldout, info


def collapse_findings(stats: dict, min_perplexity: float, max_static_agreement: float = 1.0) -> list[str]:
    """Why a codebook counts as collapsed (empty: it does not): perplexity under the floor, codes never used, or
    codes that ignore the motion (as many equal to a motionless clip's as `max_static_agreement` or more)."""
    k = len(stats["counts"])
    out = []
    if stats["perplexity"] < min_perplexity:
        out.append(f"perplexity {stats['perplexity']:.2f} of {k} codes is below latent.min_perplexity {min_perplexity}")
    if stats["unique_codes"] < k:
        out.append(f"{k - stats['unique_codes']} of {k} codes are never used")
    agreement = stats.get("static_agreement")
    if agreement is not None and agreement >= max_static_agreement:
        out.append(
            f"{100 * agreement:.1f} % of the codes equal those of the same clips held still (latent."
            f"max_static_agreement {max_static_agreement}): the codes do not see the motion (perplexity given the "
            f"transition's place in the clip {stats['perplexity_given_transition']:.2f})"
        )
    return out


def decoder_findings(l1s: dict, max_l1_over_copy: float, min_shuffled_l1_ratio: float) -> list[str]:
    """Why the decoder fails its gate (empty: it passes), from `lam_stats.decoder_l1s` on held-out clips: it does no
    better than copying the previous frame, or it does about as well with other transitions' codes (it does not
    need the codes, so they need not carry the motion)."""
    out = []
    if l1s["l1_over_copy"] >= max_l1_over_copy:
        out.append(
            f"held-out L1 {l1s['l1']:.5f} is {l1s['l1_over_copy']:.2f}x copy-L1 {l1s['copy_l1']:.5f} (copying frame t "
            f"for frame t+1; latent.max_l1_over_copy {max_l1_over_copy})"
        )
    if l1s["shuffled_l1_ratio"] < min_shuffled_l1_ratio:
        out.append(
            f"L1 with shuffled codes {l1s['shuffled_l1']:.5f} is only {l1s['shuffled_l1_ratio']:.3f}x L1 with the true "
            f"codes {l1s['l1']:.5f} (latent.min_shuffled_l1_ratio {min_shuffled_l1_ratio}): the decoder does not need "
            "the codes"
        )
    return out


def labelled_demos(cfg: Config, inputs: Mapping[str, Artifact], seed: int) -> dict | None:
    """The labelled clips of action supervision (None when `latent.action_weight` is 0): the first
    `latent.action_demos` of the demos' training episodes in a seeded order (every `holdout_every`-th held out, as
    for the videos), their action statistics, the action dimensions that vary over them (the held-out score's), and
    clips of the held-out episodes for that score (None when no held-out episode is long enough for a clip)."""
    c = cfg.latent
    if c.action_weight <= 0:
        if "demos" in inputs:
            raise ConfigError("--input demos: given, but latent.action_weight is 0 (the demos are only read for it)")
        return None
    if "demos" not in inputs:
        raise ConfigError(
            f"latent.action_weight: {c.action_weight} needs labelled clips: --input demos=ID (a `demos` artifact)"
        )
    episodes = read_episodes(episode_paths(inputs["demos"].path / "episodes"))
    train_ids, held_ids = holdout_split(len(episodes), c.holdout_every)
    order = np.random.default_rng([seed, 13]).permutation(len(train_ids))
    n = max(1, round(c.action_demos * len(train_ids)))
    chosen = sorted(train_ids[i] for i in order[:n])
    try:
        clips = LabelledClips([episodes[i] for i in chosen], c.frames, c.frame_stride)
    except EpisodeError as e:
        raise ConfigError(f"--input demos: labelled episodes {chosen}: {e}") from None
    if clips.image_hw != (cfg.data.image_size,) * 2:
        raise ConfigError(f"data.image_size: {cfg.data.image_size}, but --input demos has {clips.image_hw} frames")
    actions = clips.all_actions()
    # a dimension (all but) constant over the labelled clips (a joint never commanded) has no spread to z-score by:
    # its training targets are ~0 and a held-out value off by more than ActionStats' 1e-6 floor would score in the
    # thousands, so the held-out score leaves it out; with none varying there is nothing to supervise
    varying = [int(d) for d in np.flatnonzero(actions.astype(np.float64).std(0) > STD_FLOOR)]
    if not varying:
        raise ConfigError(
            f"--input demos: the actions of labelled episodes {chosen} are constant (std <= {STD_FLOOR:g}) in all "
            f"{actions.shape[1]} dimensions: nothing for latent.action_weight to supervise"
        )
    span = (c.frames - 1) * c.frame_stride + 1
    held_eps = [episodes[i] for i in held_ids if episodes[i].num_steps >= span]
    held = LabelledClips(held_eps, c.frames, c.frame_stride) if held_eps else None
    if c.action_batch_size % jax.device_count():
        raise ConfigError(f"latent.action_batch_size: {c.action_batch_size} is not divisible by the devices")
    return {
        "clips": clips,
        "held": held,
        "stats": ActionStats.fit(actions),
        "varying_dims": varying,
        "episodes": chosen,
        "of": len(train_ids),
    }


def mean_correlation(pred: Float[np.ndarray, "N D"], target: Float[np.ndarray, "N D"]) -> float:
    """The mean over the dimensions where `target` is not constant of the Pearson r of `pred` with it (0 where
    there are none); a constant prediction carries no linear information and scores r = 0, not the 0/0 of r."""
    pred, target = pred.astype(np.float64), target.astype(np.float64)
    dims = np.flatnonzero(np.ptp(target, 0) > 0)
    if not len(dims):
        return 0.0
    p, t = pred[:, dims] - pred[:, dims].mean(0), target[:, dims] - target[:, dims].mean(0)
    scale = np.sqrt((p**2).sum(0) * (t**2).sum(0))
    r = np.where(scale > 0, (p * t).sum(0) / np.where(scale > 0, scale, 1.0), 0.0)
    return float(np.clip(r, -1.0, 1.0).mean())


def head_scores(model: SupervisedLAM, held: LabelledClips, stats: ActionStats, dims: list[int], seed: int) -> dict:
    """The head's MSE on held-out labelled clips over the action dimensions `dims` that vary in the labelled
    training clips (std above ActionStats' floor; normalised actions: predicting the training mean scores about 1
    a dimension), and the mean Pearson r of its predictions with the actions (`mean_correlation`)."""
    ids = np.random.default_rng([seed, 7]).permutation(len(held))[: min(EVAL_CLIPS, len(held))]
    clips = jnp.asarray(np.stack([held.clip(int(i)) for i in ids]), jnp.float32) / 255
    target = stats.normalize(np.stack([held.actions(int(i)) for i in ids])).reshape(-1, len(stats.mean))[:, dims]
    pred = np.asarray(jax.jit(lambda m, x: m.head(m.lam.encode(x)))(model, clips)).reshape(-1, len(stats.mean))
    pred = pred[:, dims]
    return {
        "heldout_clips": len(ids),
        "heldout_mse": float(((pred - target) ** 2).mean()),
        "heldout_corr": mean_correlation(pred, target),
    }


def run_latent(cfg: Config, inputs: Mapping[str, Artifact], seed: int, *, work_dir: Path) -> Payload:
    c = cfg.latent
    data, heldout, sources = corpus(cfg, inputs)
    labelled = labelled_demos(cfg, inputs, seed)

    action_dim = len(labelled["stats"].mean) if labelled is not None else 0
    fresh = lambda: build_trained_module(cfg, seed, action_dim)  # noqa: E731

    if c.pretrained_encoder:  # outside weights: built eagerly, then loaded
        model = fresh()
        load_dinov2((model.lam if labelled else model).encoder_vit, c.pretrained_encoder)
    else:  # fresh weights: built sharded inside train_model's jit
        model = fresh
    lpips = LPIPS(c.lpips_net) if c.lpips_weight > 0 else None
    lpips_graphdef, lpips_state = nnx.split(lpips) if lpips is not None else (None, None)
    batch = c.run.batch_size

    def batches(step: int) -> dict:
        if labelled is None:
            return {"frames": data.batch(step, batch, seed)}
        lab = labelled["clips"]
        ids = lab.indices(step, c.action_batch_size, seed + ACTION_HEAD_SEED)
        frames = np.stack([lab.clip(int(i)) for i in ids])
        actions = labelled["stats"].normalize(np.stack([lab.actions(int(i)) for i in ids]))
        return {"frames": np.concatenate([data.batch(step, batch, seed), frames]), "actions": actions}

    trained, last = train_model(
        model,
        c.optim,
        make_loss_fn(loss_weights(cfg), flow_config(cfg), lpips_graphdef, c.action_weight),
        Prefetcher(batches, depth=c.runtime.prefetch),
        c.run,
        c.runtime,
        work_dir,
        seed=seed,
        section="latent",
        lr_multipliers=lr_multipliers(cfg),
        post_update=make_post_update(c.discard_threshold, c.max_codebook_update_step, c.code_restart),
        frozen=lpips_state,
    )
    supervised, trained = (trained, trained.lam) if labelled is not None else (None, trained)
    stats_data = heldout if heldout is not None else data  # one episode cannot be split: its own clips
    eval_ids = np.random.default_rng([seed, 7]).permutation(len(stats_data))[: min(EVAL_CLIPS, len(stats_data))]
    eval_clips = np.stack([stats_data.clip(int(i)) for i in eval_ids])
    stats = code_statistics(trained, eval_clips)
    stats["heldout"] = heldout is not None
    stats["decoder"] = decoder_l1s(trained, eval_clips, seed)
    where = "held-out" if heldout is not None else "training"
    findings = collapse_findings(stats, c.min_perplexity, c.max_static_agreement)
    if findings:
        msg = f"latent: the codebook has collapsed on {len(eval_ids)} {where} clips: " + "; ".join(findings)
        if c.on_collapse == "refuse":
            raise ConfigError(msg + " (latent.on_collapse refuse)")
        tiny = "; expected at the tiny preset (tens of steps on a few clips: its codes never spread out), not a fault"
        print(f"warning: {msg}" + (tiny if cfg.preset == "tiny" else ""), file=sys.stderr)
    dec_findings = decoder_findings(stats["decoder"], c.max_l1_over_copy, c.min_shuffled_l1_ratio)
    if dec_findings:
        msg = f"latent: the decoder fails its gate on {len(eval_ids)} {where} clips: " + "; ".join(dec_findings)
        if c.on_decoder_gate == "refuse":
            raise ConfigError(msg + " (latent.on_decoder_gate refuse)")
        print(f"warning: {msg}", file=sys.stderr)
    shape = lam_shape(cfg)
    files = {
        "params.npz": state_to_npz(nnx.state(trained)),
        "lam.json": json.dumps(shape.__dict__, indent=1, sort_keys=True).encode(),
        "metrics.jsonl": (work_dir / "metrics.jsonl").read_bytes(),
        "codes.json": json.dumps(stats, indent=1).encode(),
    }
    action_metrics = {}
    if labelled is not None:
        head_info = {
            "shape": dataclasses.asdict(supervised.head.shape),
            "stats": {"mean": labelled["stats"].mean, "std": labelled["stats"].std},
            "frame_stride": c.frame_stride,
            "episodes": labelled["episodes"],
            "varying_dims": labelled["varying_dims"],
        }
        files["action_head.npz"] = state_to_npz(nnx.state(supervised.head))
        files["action_head.json"] = json.dumps(head_info, indent=1).encode()
        action_metrics = {
            "action/labelled_episodes": len(labelled["episodes"]),
            "action/train_episodes": labelled["of"],
            "action/labelled_clips": len(labelled["clips"]),
            "action/varying_dims": len(labelled["varying_dims"]),
            "action/loss": float(np.asarray(last["action_loss"])),
        }
        if labelled["held"] is not None:
            scores = head_scores(supervised, labelled["held"], labelled["stats"], labelled["varying_dims"], seed)
            action_metrics.update({f"action/{k}": v for k, v in scores.items()})
        else:  # no held-out episode (holdout_every 0, one demo) or none long enough for a clip: no held-out score
            action_metrics["action/heldout_clips"] = 0
    if isinstance(data, MixtureClips):
        for row, n in zip(sources, data.counts(c.run.steps, batch, seed), strict=True):
            row["samples"] = int(n)
    metrics = {
        "clips": len(data),
        "skipped_episodes": sum(getattr(d, "skipped", 0) for d in getattr(data, "sources", [data])),
        "sources": sources,
        "steps": c.run.steps,
        **{k: float(np.asarray(last[k])) for k in ("loss", "l1", "lpips", "flow") if k in last},
        **{
            f"codes/{k}": stats[k]
            for k in ("perplexity", "unique_codes", "entropy_bits", "perplexity_given_transition", "static_agreement")
        },
        "codes/perplexity_per_position": stats["perplexity_per_position"],
        "codes/heldout": stats["heldout"],
        "codes/collapsed": bool(findings),
        "codes/findings": findings,
        **{f"decoder/{k}": v for k, v in stats["decoder"].items()},
        "decoder/failed": bool(dec_findings),
        "decoder/findings": dec_findings,
        **action_metrics,
    }
    return Payload(files=files, metrics=metrics)


def label_windows(num_steps: int, horizon: int, stride: int = 1) -> np.ndarray:
    """[T, horizon + 2] frame indices: the window [t-k, t, t+k .. t+horizon*k] for every t (k the LAM's frame
    stride), clamped to the episode."""
    t = np.arange(num_steps)[:, None] + stride * np.arange(-HISTORY, horizon + 1)[None]
    return np.clip(t, 0, num_steps - 1)


def _window_batches(episodes, horizon: int, batch: int, stride: int = 1):
    """Fixed-size labelling batches over the windows of all `episodes` (consumed one by one), in order.

    Yields (frames uint8 [batch + (horizon + 1) * stride, H, W, 3], idx int32 [batch, horizon + 2], valid): the
    windows of `batch` consecutive steps of the concatenated episodes all lie in one span of frames, so a batch ships
    each frame about once (not horizon + 2 times) and the device gathers the windows; rows past `valid` are padding.
    """
    span = batch + (HISTORY + horizon) * stride
    frames, base, step = None, 0, 0  # the decoded frames from global frame `base` on; the next step to label
    windows = []  # global frame ids of the windows not yet labelled
    it = iter(episodes)
    done = False
    while True:
        while not done and (frames is None or base + len(frames) < step + span):
            ep = next(it, None)
            if ep is None:
                done = True
                break
            offset = base + (0 if frames is None else len(frames))
            windows.append(offset + label_windows(ep.num_steps, horizon, stride))
            frames = ep.frames if frames is None else np.concatenate([frames, ep.frames])
        if not windows:
            return
        pending = np.concatenate(windows)
        chunk, rest = pending[:batch], pending[batch:]
        # base == max(step - HISTORY * stride, 0): the windows of steps step .. step+batch-1 read frames
        # [base, base + span)
        local = frames[:span]
        local = np.concatenate([local, np.zeros((span - len(local), *local.shape[1:]), local.dtype)])
        idx = np.concatenate([chunk, np.repeat(chunk[-1:], batch - len(chunk), 0)]) - base  # one compiled shape
        yield local, idx.astype(np.int32), len(chunk)
        step += len(chunk)
        windows = [rest] if len(rest) else []
        keep = max(step - HISTORY * stride, 0)
        frames, base = frames[keep - base :], keep


def label_episodes(model: LatentActionModel, episodes, horizon: int, batch: int, stride: int = 1) -> list[np.ndarray]:
    """Per episode uint8 [T, horizon, C]: codes of transitions t -> t+k ... t+(horizon-1)k -> t+horizon*k, k the
    frame stride the LAM was trained at (1: consecutive frames; the windows are clamped to the episode's end).

    The windows of all episodes go through one compiled shape in fixed-size batches (no compile per episode
    length, no padding per episode); the device gathers each batch's windows from its frame span, and batch k+1
    is dispatched before batch k's codes are fetched, so transfer, compute and the host's decoding overlap.
    A window's codes do not depend on the other windows in its batch: this equals labelling episode by episode.
    (Up to rounding: batched matmuls round differently at another `batch`, so `latent.label_batch` is in the id.)
    """
    lengths = []

    def counted():
        for ep in episodes:
            lengths.append(ep.num_steps)
            yield ep

    graphdef, state = nnx.split(model)
    infer = _infer_windows(graphdef)
    codes, inflight = [], deque()
    for frames, idx, valid in _window_batches(counted(), horizon, batch, stride):
        inflight.append((infer(state, jnp.asarray(frames), jnp.asarray(idx)), valid))
        if len(inflight) > 1:
            ids, n = inflight.popleft()
            codes.append(np.asarray(ids)[:n])
    codes += [np.asarray(ids)[:n] for ids, n in inflight]
    if not lengths:
        return []
    flat = np.concatenate(codes)[:, HISTORY : HISTORY + horizon].astype(np.uint8)  # drop transition t-1 -> t
    return np.split(flat, np.cumsum(lengths)[:-1])


@functools.cache
def _infer_windows(graphdef):
    """The jitted labeller of one model structure: gather windows from a frame span, then hard codes."""

    @jax.jit
    def infer(state, frames, idx):
        model = nnx.merge(graphdef, state)
        return model.infer_window_codes(frames.astype(jnp.float32) / 255, idx)

    return infer


def _run_labels(role: str, cfg: Config, inputs: Mapping[str, Artifact], seed: int) -> Payload:
    del seed  # labelling is deterministic given the model
    model = load_lam(inputs["lam"])
    if model.shape.codebook_size > 256:
        raise ConfigError(
            f"latent.model.codebook_size: labels are stored as uint8, got {model.shape.codebook_size} codes"
        )
    paths = episode_paths(inputs[role].path / "episodes")
    episodes = iter_episodes(paths)  # decoded ahead on threads; a few episodes in memory at a time
    # the LAM's clips' frame stride, from its manifest: a gap-k LAM labels gap-k transitions (docs/latent_actions.md)
    stride = int(inputs["lam"].config.get("latent", {}).get("frame_stride", 1))
    labels = label_episodes(model, episodes, cfg.data.horizon, cfg.latent.label_batch, stride)
    root = inputs[role].path
    names = [str(p.relative_to(root)) for p in paths]
    buf = io.BytesIO()
    np.savez(buf, **dict(zip(names, labels, strict=True)))
    all_codes = np.concatenate([x.reshape(-1) for x in labels])
    counts = np.bincount(all_codes, minlength=model.shape.codebook_size)
    return Payload(
        files={"labels.npz": buf.getvalue()},
        metrics={
            "episodes": len(labels),
            "steps": int(sum(len(x) for x in labels)),
            "horizon": cfg.data.horizon,
            "codes_per_transition": model.shape.codes_per_transition,
            "codebook_size": model.shape.codebook_size,
            "frame_stride": stride,
            "perplexity": float(nsvq.perplexity(jnp.asarray(counts))),
        },
    )


def run_labels(cfg, inputs, seed):
    return _run_labels("videos", cfg, inputs, seed)


def run_demo_labels(cfg, inputs, seed):
    return _run_labels("demos", cfg, inputs, seed)


LATENT = Stage(
    "latent",
    SCHEMA_VERSION,
    ("data.image_size", "latent"),
    {**{r: "videos" for r in SOURCES}, "demos": "demos"},
    run_latent,
    "Train the latent action model (ST-transformer IDM + NSVQ + causal FiLM decoder) on the videos.",
    resumable=True,
    # --input videos_2=ID [--input videos_3=ID] with --latent.mix_weights W1,W2[,W3]; --input demos=ID with
    # --latent.action_weight W (action supervision)
    optional=(*SOURCES[1:], "demos"),
    excludes=("latent.label_batch",),
)
LABELS = Stage(
    "labels",
    LABEL_SCHEMA_VERSION,
    ("data.horizon", "latent.label_batch"),  # the model itself comes in as the `lam` input
    {"lam": "latent", "videos": "videos"},
    run_labels,
    "Latent action chunks (14 x codes per transition) for every step of the videos.",
)
DEMO_LABELS = Stage(
    "demo_labels",
    LABEL_SCHEMA_VERSION,
    ("data.horizon", "latent.label_batch"),
    {"lam": "latent", "demos": "demos"},
    run_demo_labels,
    "Latent action chunks for every step of the demos.",
)


def main(argv=None) -> int:
    return runner_main([LATENT, LABELS, DEMO_LABELS], argv, prog="python -m stages.latent")


if __name__ == "__main__":
    raise SystemExit(main())
