"""finetune_visuomotor: the calibrating baseline, a pixel policy trained on the same demos (docs/baseline.md).

Stage `finetune_visuomotor` (input: `demos` only; `--finetune.init visuomotor`): a Diffusion-Policy-style policy
(models/visuomotor_head.py: GroupNorm ResNet over frames t-1 and t, the instruction pooled, the proprio vector where
`finetune.visuomotor.proprio`, a FiLM 1D-conv flow-matching head over the chunk), from random init, on exactly the
first `finetune.num_demos` training demos, with ViPRA-FM's flow settings and chunk (`finetune.*`) and its own
optimiser and run (`finetune.visuomotor.optim`, `.run`).
No tokenizer, no LAM, no pretraining: its id covers the keys it reads only.
Writes: `params.npz` (with the proprio statistics), `visuomotor.json` + `action.json` (shapes),
`action_stats.json`, `text_tokenizer.json` (BPE), `metrics.jsonl`, and `eval.json`: on the validation demos,
the MSE of sampled chunks (normalised units) against the demonstrated ones, overall and first action, as
`finetune`'s, beside the mean predictor's (the training actions' mean) on the same windows.
Usage:
    python -m stages.finetune --preset tiny --finetune.init visuomotor [--finetune.visuomotor.proprio true]
"""

from __future__ import annotations

import json
from collections.abc import Mapping
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from stages.runner import Payload, Stage, training_seed
from vipra_jax.artifacts import Artifact
from vipra_jax.config import Config
from vipra_jax.data.clips import step_indices
from vipra_jax.data.demos import demo_files, load_pixel_demos
from vipra_jax.data.pixel_windows import PixelWindows
from vipra_jax.data.token_windows import instruction_table
from vipra_jax.loaders.policy import visuomotor_files, visuomotor_head_from_config, visuomotor_shape
from vipra_jax.models.action_norm import ActionStats
from vipra_jax.models.batch import Actions, Observation
from vipra_jax.models.text import BPETokenizer
from vipra_jax.models.visuomotor_head import VisuomotorHead
from vipra_jax.policy.policy import TextRows
from vipra_jax.train.run import train_model
from vipra_jax.train.snapshots import snapshot_name
from vipra_jax.train.visuomotor_objective import make_loss_fn

SCHEMA_VERSION = 1


def evaluate(
    model: VisuomotorHead, windows: PixelWindows, stats: ActionStats, mean_action, cfg: Config, seed: int
) -> dict[str, float]:
    """Validation demos: MSE of sampled chunks vs the demonstrated ones (normalised units), overall and first step,
    on the windows `stages.finetune.evaluate` draws, and the mean predictor's on the same windows."""
    c, batch = cfg.finetune, cfg.finetune.visuomotor.run.batch_size
    ids = np.random.default_rng([seed, 19]).permutation(len(windows))[: max(c.eval_windows, batch)]
    ids = np.resize(ids, max(batch, len(ids) - len(ids) % batch))
    fn = jax.jit(lambda m, obs, k: m.sample_actions(k, obs))
    errs, first, mean_errs, mean_first = [], [], [], []
    key = jax.random.PRNGKey(seed)
    for s in range(0, len(ids), batch):
        obs, chunk = windows.gather(ids[s : s + batch])
        target = stats.normalize(chunk).astype(np.float32)
        key, sub = jax.random.split(key)
        pred = np.asarray(fn(model, jax.tree.map(jnp.asarray, obs), sub))
        errs.append(np.mean((pred - target) ** 2))
        first.append(np.mean((pred[:, 0] - target[:, 0]) ** 2))
        mean_errs.append(np.mean((mean_action - target) ** 2))
        mean_first.append(np.mean((mean_action - target[:, 0]) ** 2))
    out = {
        "action_mse": float(np.mean(errs)),
        "first_action_mse": float(np.mean(first)),
        "mean_predictor_mse": float(np.mean(mean_errs)),
        "mean_predictor_first_mse": float(np.mean(mean_first)),
        "windows": int(len(ids)),
    }
    out["mse_vs_mean_predictor"] = out["action_mse"] / max(out["mean_predictor_mse"], 1e-12)
    return out


def run_finetune_visuomotor(cfg: Config, inputs: Mapping[str, Artifact], seed: int, *, work_dir: Path) -> Payload:
    c, v = cfg.finetune, cfg.finetune.visuomotor
    train_files, val_files = demo_files(inputs["demos"], c.num_demos)
    names = train_files + val_files
    frames, actions, proprio, instructions = load_pixel_demos(inputs["demos"], names, v.proprio)
    train_ids, val_ids = list(range(len(train_files))), list(range(len(train_files), len(names)))
    train_actions = np.concatenate([actions[i] for i in train_ids])
    stats = ActionStats.fit(train_actions)
    bpe = BPETokenizer.train([instructions[i] for i in train_ids], v.bpe_vocab) if v.text_encoder == "bpe" else None
    shape = visuomotor_shape(cfg, int(frames[0].shape[1]), bpe.vocab_size if bpe else 0)
    val_seed, seed = seed, training_seed(c.train_seed, seed)  # validation keeps the chain's windows and draws
    model = visuomotor_head_from_config(cfg, shape, seed)
    if proprio is not None:
        train_proprio = np.concatenate([proprio[i] for i in train_ids])
        model.set_proprio_stats(train_proprio.mean(0), train_proprio.std(0) + 1e-6)
    table, rows = instruction_table(instructions)
    text = TextRows(shape.text_encoder, shape.text_len, bpe).rows(table)

    def windows(ids):
        return PixelWindows(
            [frames[i] for i in ids],
            [actions[i] for i in ids],
            rows[ids],
            text,
            shape.horizon,
            None if proprio is None else [proprio[i] for i in ids],
            [names[i] for i in ids],
        )

    train = windows(train_ids)

    def train_batch(step: int) -> tuple[Observation, Actions]:
        obs, chunk = train.gather(step_indices(len(train), step, v.run.batch_size, seed))
        return obs, Actions(stats.normalize(chunk).astype(np.float32))

    trained, last = train_model(
        model,
        v.optim,
        make_loss_fn(v.augment, v.shift_pad),
        train_batch,
        v.run,
        c.runtime,
        work_dir,
        seed=seed,
        section="finetune.visuomotor",
    )
    mean_action = stats.normalize(train_actions).mean(0).astype(np.float32)
    val = evaluate(trained, windows(val_ids), stats, mean_action, cfg, val_seed) if val_ids else None
    report = {"validation": val, "train_demos": train_files, "val_demos": val_files}
    files = {
        **visuomotor_files(trained, stats, bpe),
        "metrics.jsonl": (work_dir / "metrics.jsonl").read_bytes(),
        "eval.json": json.dumps(report, indent=1).encode(),
        # the budget curve's weights: `eval.snapshot_step` evaluates one (`finetune.visuomotor.run.snapshot_steps`)
        **{snapshot_name(s): (work_dir / snapshot_name(s)).read_bytes() for s in v.run.snapshot_steps},
    }
    metrics = {
        "steps": v.run.steps,
        "demos": len(train_files),
        "val_demos": len(val_files),
        "windows": len(train),
        "init": "visuomotor",
        "proprio": bool(v.proprio),
        "train_seed": seed,
        **{f"train/{k}": float(np.asarray(x)) for k, x in last.items() if k in ("loss", "fm")},
        **{f"val/{k}": x for k, x in (val or {}).items()},
    }
    return Payload(files=files, metrics=metrics)


# the `finetune` keys this stage never reads (the token policies' head, +SP3, pixel tokens, augmentation flag)
UNREAD = (
    "finetune.init",
    "finetune.model.head",
    "finetune.model.action_attention",
    "finetune.model.bins",
    "finetune.model.future_frame_loss",
    "finetune.model.dropout",
    *(f"finetune.model.{k}" for k in ("pixel_encoder", "pixel_tokens", "pixel_widths", "pixel_blocks")),
    *(f"finetune.model.{k}" for k in ("pixel_groups", "pixel_stem_stride", "pixel_keypoints")),
    "finetune.future_frame_weight",
    "finetune.augment",
    "finetune.optim",  # the baseline trains by finetune.visuomotor.optim and .run
    "finetune.run",
)
FINETUNE_VISUOMOTOR = Stage(
    "finetune_visuomotor",
    SCHEMA_VERSION,
    ("data.horizon", "data.action_dim", "finetune"),
    {"demos": "demos"},
    run_finetune_visuomotor,
    "The calibrating baseline: a visuomotor pixel policy (GroupNorm ResNet + flow-matching chunk head) on the demos.",
    resumable=True,
    excludes=UNREAD,
)
