"""finetune: train the action decoder on the demos, from the pretrained model (ViPRA) or from random init (Scratch).

Two stages share one run function:
- `finetune` (inputs: `pretrain`, `demos`, `demo_image_tokens`, `tokenizer`): the pretrained video model plus a
  fresh action head, `--finetune.model.head fm|ar`; with `--finetune.model.pixel_encoder resnet` over a model
  pretrained with pixel tokens of the same layout (`pretrain.model.pixel_encoder resnet`), its pixel encoder too.
- `finetune_scratch` (inputs: `demos`, `demo_image_tokens`, `tokenizer`; `--finetune.init scratch`): the same
  architecture, built from `pretrain.model` (and the LAM codebook's `latent.model.codebook_size` and `code_grid`),
  randomly initialised; it has no pretrain input, so it cannot read pretrained weights, and its id covers those
  model parts only: `pretrain.optim` and the rest of `pretrain` are never read, nor `pretrain.model.pixel_*`
  (its pixel tokens, if any, are `finetune.model`'s, fresh).
Both write: weights (`params.npz`), `model.json` + `action.json` (shapes), `action_stats.json` (z-score, gripper
raw), `bins.json` (AR: edges and the value each bin decodes to), `text_tokenizer.json` (BPE), the training log,
`snapshots/step_NNNNN/params.npz` (the weights at each of `finetune.run.snapshot_steps`, for the budget curve),
and `eval.json`: on the demos artifact's validation demos (never trained on), the MSE of sampled chunks
(normalised units) against the demonstrated ones (sampled with `finetune.val_flow_steps` Euler steps: the only
steps this stage integrates, so in its id; inference's are the eval's, `eval.flow_steps`), and the demo files of
either split. Training uses exactly the first `finetune.num_demos` training demos.
Usage:
    python -m stages.finetune --preset tiny --seed 0 [--finetune.model.head ar] [--finetune.init scratch]
`--finetune.init visuomotor` builds the pixel baseline instead (`finetune_visuomotor`, stages/visuomotor.py).
"""

from __future__ import annotations

import dataclasses
import json
import sys
from collections.abc import Mapping
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
from flax import nnx

from stages.runner import Payload, Stage, training_seed
from stages.runner import main as runner_main
from vipra_jax import config_cli
from vipra_jax.artifacts import Artifact
from vipra_jax.config import Config, ConfigError, VideoModelConfig
from vipra_jax.data.chunk_batch import chunk_batch
from vipra_jax.data.clips import step_indices
from vipra_jax.data.demos import demo_files, demo_windows, load_demos
from vipra_jax.data.token_corpus import load_tokens
from vipra_jax.data.token_windows import instruction_table
from vipra_jax.loaders.policy import fit_bins, head_from_config, load_pretrained_weights, policy_files
from vipra_jax.loaders.tokenizer import load_tokenizer
from vipra_jax.loaders.video_model import load_pretrained, video_shape
from vipra_jax.models.action_norm import ActionBins, ActionStats
from vipra_jax.models.batch import Actions, Observation
from vipra_jax.models.text import BPETokenizer
from vipra_jax.models.video_action_head import VideoActionHead
from vipra_jax.policy.policy import TextRows
from vipra_jax.store_env import run_command
from vipra_jax.train.finetune_objective import make_loss_fn, with_augmented_frames
from vipra_jax.train.run import train_model
from vipra_jax.train.snapshots import snapshot_name

# 2: exactly `num_demos` training demos, validation demos scored; 3: action_chunk, +SP3 coupling; 4: augment;
# AR bins.json holds per-bin decode values (the mean of each bin's training actions). The pixel encoder
# (finetune.model.pixel_*) kept the version: configs without it build what they built (their ids stay)
SCHEMA_VERSION = 4


def check_inputs(inputs: Mapping[str, Artifact]) -> None:
    """The demo tokens, the tokenizer and the pretrained model must belong together."""
    demos = inputs["demos"]
    if inputs["demo_image_tokens"].manifest["inputs"].get("demos") != demos.id:
        raise ConfigError(
            f"--input demo_image_tokens: {inputs['demo_image_tokens'].id} was not made from demos/{demos.id}"
        )
    tok_id = inputs["tokenizer"].id
    if inputs["demo_image_tokens"].manifest["inputs"].get("tokenizer") != tok_id:
        raise ConfigError(f"--input demo_image_tokens: made by another tokenizer than tokenizer/{tok_id}")
    if "pretrain" in inputs:
        made_by = inputs["pretrain"].manifest["inputs"].get("tokenizer")
        if made_by is None:
            raise ConfigError(
                f"--input pretrain: {inputs['pretrain'].id} names no tokenizer input (built before "
                "pretrain took one); rebuild it with make pretrain"
            )
        if made_by != tok_id:
            raise ConfigError(
                f"--input pretrain: {inputs['pretrain'].id} was pretrained on tokenizer/{made_by}'s "
                f"tokens, not tokenizer/{tok_id}'s"
            )


def _base_model(
    cfg: Config, inputs: Mapping[str, Artifact], seed: int, instructions: list[str], bins: ActionBins | None = None
) -> tuple[VideoActionHead, BPETokenizer | None]:
    """(policy model, BPE or None): pretrained video weights, or the same architecture at random init."""
    if "pretrain" in inputs:
        video, bpe = load_pretrained(inputs["pretrain"], cfg.finetune.pretrain_step)
        model = head_from_config(cfg, video.shape, seed, bins)
        load_pretrained_weights(model, video, f"pretrain/{inputs['pretrain'].id}")
        return model, bpe
    tok_shape, _ = load_tokens(inputs["demo_image_tokens"])
    video, lam = cfg.pretrain.model, cfg.latent.model  # exactly what FINETUNE_SCRATCH reads of these sections
    bpe = BPETokenizer.train(instructions, video.bpe_vocab) if video.text_encoder == "bpe" else None
    # pretraining's pixel tokens are not Scratch's (its own are finetune.model's): not read, not checked
    no_pixels = config_cli.override(cfg, {"pretrain.model.pixel_encoder": "none"})
    shape = video_shape(
        no_pixels,
        bpe.vocab_size if bpe else 0,
        tok_shape.codebook_size,
        tok_shape.tokens_per_frame,
        lam.codebook_size,
        lam.code_grid**2,
    )
    return head_from_config(cfg, shape, seed, bins), bpe


def evaluate(model: VideoActionHead, windows, stats, cfg: Config, seed: int) -> dict[str, float]:
    """Validation demos: MSE of sampled chunks vs the demonstrated ones (normalised units), overall and first step."""
    c, batch = cfg.finetune, cfg.finetune.run.batch_size
    ids = np.random.default_rng([seed, 19]).permutation(len(windows))[: max(c.eval_windows, batch)]
    ids = np.resize(ids, max(batch, len(ids) - len(ids) % batch))
    fn = jax.jit(lambda m, obs, k: m.sample_actions(k, obs))
    errs, first = [], []
    key = jax.random.PRNGKey(seed)
    for s in range(0, len(ids), batch):
        obs, actions = chunk_batch(windows, ids[s : s + batch], stats, None, future=False)
        key, sub = jax.random.split(key)
        pred = np.asarray(fn(model, jax.tree.map(jnp.asarray, obs), sub))
        errs.append(np.mean((pred - actions.chunk) ** 2))
        first.append(np.mean((pred[:, 0] - actions.chunk[:, 0]) ** 2))
    return {"action_mse": float(np.mean(errs)), "first_action_mse": float(np.mean(first)), "windows": int(len(ids))}


def run_finetune(cfg: Config, inputs: Mapping[str, Artifact], seed: int, *, work_dir: Path) -> Payload:
    c = cfg.finetune
    check_inputs(inputs)
    if c.pretrain_step and "pretrain" not in inputs:
        raise ConfigError(f"finetune.pretrain_step: {c.pretrain_step}, but a Scratch policy reads no pretrain weights")
    unset = type(c)()  # the defaults: what an augmentation key reads when nothing augments
    for key in ("augment_frames", "augment_style", "augment_shift_pad", "augment_tokens"):
        if getattr(c, key) != getattr(unset, key) and not c.augment:
            raise ConfigError(f"finetune.{key}: {getattr(c, key)!r} needs finetune.augment true (none augments)")
    if not c.augment_tokens and c.model.pixel_encoder == "none":
        raise ConfigError(
            "finetune.augment_tokens: false augments only the pixel encoder's frames, "
            "and finetune.model.pixel_encoder is 'none' (nothing would be augmented)"
        )
    train_files, val_files = demo_files(inputs["demos"], c.num_demos)
    names = train_files + val_files
    # pixels where the step augments them (training demos) and where the policy reads them (every demo)
    pixel_policy = c.model.pixel_encoder != "none"
    with_frames = names if pixel_policy else train_files if c.augment else ()
    tokens, actions, instructions, frames = load_demos(inputs, names, with_frames)
    train_ids, val_ids = list(range(len(train_files))), list(range(len(train_files), len(names)))
    train_actions = np.concatenate([actions[i] for i in train_ids])
    stats = ActionStats.fit(train_actions)
    # before the model: the AR head decodes with its bins (fitting takes no random draws)
    bins = fit_bins(cfg, stats.normalize(train_actions))
    val_seed, seed = seed, training_seed(c.train_seed, seed)
    model, bpe = _base_model(cfg, inputs, seed, [instructions[i] for i in train_ids], bins)
    shape = model.video.shape
    table, rows = instruction_table(instructions)
    text = TextRows(shape.text_encoder, shape.text_len, bpe).rows(table)

    loaded = (tokens, actions, instructions, frames)

    def windows(ids, pixels: bool):
        return demo_windows(loaded, names, ids, rows, text, cfg.data.horizon, c.model.action_chunk, pixels)

    # augmentation works on pixels, so the training windows carry frames; validation scores un-augmented tokens
    # (and, for a policy with a pixel encoder, un-augmented frames)
    train = windows(train_ids, c.augment or pixel_policy)
    val_windows = windows(val_ids, pixel_policy) if val_ids else None
    loss_fn = make_loss_fn()
    frozen = None
    if c.augment or pixel_policy:
        tokenizer = load_tokenizer(inputs["tokenizer"])
        if tokenizer.shape.image_size != train.images[0].shape[1]:
            key = "finetune.augment" if c.augment else "finetune.model.pixel_encoder"
            raise ConfigError(
                f"{key}: the demos' frames are {train.images[0].shape[1]} px, "
                f"tokenizer/{inputs['tokenizer'].id} takes {tokenizer.shape.image_size} px (the loop renders those)"
            )
    if c.augment:
        tok_graphdef, frozen = nnx.split(tokenizer)
        loss_fn = with_augmented_frames(
            loss_fn,
            tok_graphdef,
            frames=c.augment_frames,
            style=c.augment_style,
            shift_pad=c.augment_shift_pad,
            tokens=c.augment_tokens,
        )

    def train_batch(step: int) -> tuple[Observation, Actions]:
        ids = step_indices(len(train), step, c.run.batch_size, seed)
        return chunk_batch(train, ids, stats, bins, future=c.model.future_frame_loss)  # only +SP3 reads frame t+H

    trained, last = train_model(
        model, c.optim, loss_fn, train_batch, c.run, c.runtime, work_dir, seed=seed, section="finetune", frozen=frozen
    )
    # no validation demos (e.g. ingested ones): nothing to score, and eval.json says so
    val = evaluate(trained, val_windows, stats, cfg, val_seed) if val_windows is not None else None
    report = {"validation": val, "train_demos": train_files, "val_demos": val_files}
    files = {
        **policy_files(trained, stats, bpe),
        "metrics.jsonl": (work_dir / "metrics.jsonl").read_bytes(),
        "eval.json": json.dumps(report, indent=1).encode(),
        # the budget curve's weights: `eval.snapshot_step` evaluates one (`finetune.run.snapshot_steps`)
        **{snapshot_name(s): (work_dir / snapshot_name(s)).read_bytes() for s in c.run.snapshot_steps},
    }
    metrics = {
        "steps": c.run.steps,
        "demos": len(train_files),
        "val_demos": len(val_files),
        "windows": len(train),
        "init": "pretrained" if "pretrain" in inputs else "scratch",
        "train_seed": seed,
        **{
            f"train/{k}": float(np.asarray(v))
            for k, v in last.items()
            if k in ("loss", "fm", "ce/actions", "ce/future")
        },
        **{f"val/{k}": v for k, v in (val or {}).items()},
    }
    return Payload(files=files, metrics=metrics)


_INPUTS = {"demos": "demos", "demo_image_tokens": "demo_image_tokens", "tokenizer": "tokenizer"}
PRETRAIN_PIXEL_FIELDS = tuple(f.name for f in dataclasses.fields(VideoModelConfig) if f.name.startswith("pixel_"))
FINETUNE = Stage(
    "finetune",
    SCHEMA_VERSION,
    ("data.horizon", "data.action_dim", "finetune"),
    {"pretrain": "pretrain", **_INPUTS},
    run_finetune,
    "Finetune the pretrained video model into a policy (flow matching or action bins) on the demos.",
    resumable=True,
    excludes=("finetune.visuomotor",),  # the pixel baseline's part (stages/visuomotor.py)
)
FINETUNE_SCRATCH = Stage(
    "finetune_scratch",
    SCHEMA_VERSION,
    # the video model's architecture comes from the config, not from an artifact: its model parts, nothing else
    (
        "data.horizon",
        "data.action_dim",
        "latent.model.codebook_size",
        "latent.model.code_grid",
        "pretrain.model",
        "finetune",
    ),
    _INPUTS,
    run_finetune,
    "The Scratch baseline: the same policy architecture from random init, trained on the demos.",
    resumable=True,
    # the baseline's part, and pretraining's pixel tokens: a policy's own are finetune.model's (`without_pixels`)
    excludes=("finetune.visuomotor", *(f"pretrain.model.{f}" for f in PRETRAIN_PIXEL_FIELDS)),
)


def stage_for(cfg: Config) -> Stage:
    """The stage `finetune.init` names: `finetune`, `finetune_scratch` or the pixel baseline's."""
    if cfg.finetune.init == "visuomotor":
        from stages.visuomotor import FINETUNE_VISUOMOTOR  # noqa: PLC0415

        return FINETUNE_VISUOMOTOR
    return FINETUNE if cfg.finetune.init == "pretrained" else FINETUNE_SCRATCH


def main(argv=None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    return run_command(
        lambda: runner_main([stage_for(config_cli.parse_args(argv)[0])], argv, prog="python -m stages.finetune")
    )


if __name__ == "__main__":
    raise SystemExit(main())
