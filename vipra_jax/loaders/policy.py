"""Policy heads from the config, and runtime policies from artifacts: the one place the head's class is chosen.

- `action_shape(cfg)`: the head `finetune.model` describes (its kind, chunk, bins, attention, +SP3, dropout);
- `load_pretrained_weights(model, video, source)`: a pretrained video model's weights (and its pixel encoder, where
  the policy has one of the same layout) into a fresh policy;
- `make_head(video, action, ...)`: `FlowMatchingHead` or `BinnedHead` by `action.kind` (`HEADS`), with the
  section's training settings (`head_from_config(cfg, video, ...)` reads them from a config); `fit_bins`: what the
  head fits on the training actions before it is built (AR's bins);
- `policy_files(model, stats, bpe)`: the model's part of a `finetune` artifact (`params.npz`, `model.json`,
  `action.json`, `action_stats.json`, the head's own files such as AR's `bins.json`, BPE's `text_tokenizer.json`);
- `visuomotor_shape(cfg, image_size, text_vocab)` / `visuomotor_head_from_config(...)` / `visuomotor_files(...)`:
  the same for the pixel baseline (`finetune_visuomotor`, models/visuomotor_head.py);
- `load_policy(store, art, ...)`: the `Policy` of such an artifact (its final weights or a snapshot's), sampled
  with the eval's knobs (`eval.flow_steps`, `eval.noise`: the eval's, the server's or the offline diagnostics'
  settings, never the finetune id's); what it reads of the artifact's own config it reads from the manifest's
  recorded keys (`recorded_flow`), never by rebuilding a whole `Config`;
- `sampling_knobs(argv, prog)`: those two knobs from a command line that has no plan (`vipra serve`,
  `python -m evals.policy_offline`).
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence

import numpy as np
from flax import nnx
from jaxtyping import Float

from vipra_jax import config as config_lib
from vipra_jax.artifacts import Artifact, Store
from vipra_jax.config import Config, ConfigError
from vipra_jax.loaders.tokenizer import load_tokenizer
from vipra_jax.loaders.video_model import check_pixel_layout, video_shape_from_json, video_shape_to_json
from vipra_jax.models.action_norm import ActionBins, ActionStats
from vipra_jax.models.ar_head import BinnedHead
from vipra_jax.models.fm_head import FlowMatching, FlowMatchingHead
from vipra_jax.models.text import BPETokenizer
from vipra_jax.models.video_action_head import ActionShape, VideoActionHead
from vipra_jax.models.video_model import VideoModel, VideoModelShape
from vipra_jax.models.visuomotor_head import PROPRIO_DIM, ShapeError, VisuomotorHead, VisuomotorShape
from vipra_jax.policy.policy import Policy, TextRows
from vipra_jax.train.params_io import load_npz_model, state_to_npz
from vipra_jax.train.snapshots import weights_name


def action_shape(cfg: Config) -> ActionShape:
    m = dataclasses.asdict(cfg.finetune.model)
    if not 1 <= m["action_chunk"] <= cfg.data.horizon:
        raise ConfigError(
            f"finetune.model.action_chunk: expected 1..data.horizon={cfg.data.horizon}, got {m['action_chunk']}"
        )
    if m["pixel_encoder"] != "none":
        check_pixel_layout("finetune.model", m["pixel_widths"], m["pixel_groups"])
    return ActionShape(action_dim=cfg.data.action_dim, **m)


# the pixel encoder's layout: a pretrained encoder loads into a policy's only where every one of these agrees
PIXEL_LAYOUT = ("pixel_tokens", "pixel_widths", "pixel_blocks", "pixel_groups", "pixel_stem_stride", "pixel_keypoints")


def load_pretrained_weights(model: VideoActionHead, video: VideoModel, source: str) -> bool:
    """Copy a pretrained video model's weights into a fresh policy: the decoder, embeddings and heads into
    `model.video`; its pixel encoder (`pretrain.model.pixel_encoder resnet`) into `model.pixel_tokens` where the
    policy has one (`finetune.model.pixel_encoder resnet`) of the same layout, which a differing layout refuses,
    naming both fields. A policy without pixel tokens leaves a pretrained encoder out; one with them over a video
    model pretrained without keeps its fresh encoder. `source` names the artifact in errors. Returns whether the
    pixel weights were loaded."""
    state = nnx.state(video)
    nnx.update(model.video, nnx.State({k: v for k, v in state.items() if k != "pixel_tokens"}))
    pre, action = video.shape, model.action
    if pre.pixels is None or action.pixels is None:
        return False
    for name in PIXEL_LAYOUT:
        want, got = getattr(action, name), getattr(pre, name)
        if want != got:
            shown = lambda v: list(v) if isinstance(v, tuple) else v  # noqa: E731
            raise ConfigError(
                f"finetune.model.{name}: {shown(want)}, but {source} was pretrained with pretrain.model.{name} "
                f"{shown(got)}; expected the same pixel-encoder layout to load its weights (set them equal, or "
                "pretrain with pretrain.model.pixel_encoder none)"
            )
    nnx.update(model.pixel_tokens, state["pixel_tokens"])
    return True


HEADS: dict[str, type[VideoActionHead]] = {"fm": FlowMatchingHead, "ar": BinnedHead}


def head_class(action: ActionShape) -> type[VideoActionHead]:
    """The class of the head `action.kind` names (the one place FM vs AR is decided)."""
    if action.kind not in HEADS:
        raise ConfigError(f"finetune.model.head: expected one of {sorted(HEADS)}, got {action.kind!r}")
    return HEADS[action.kind]


def make_head(
    video: VideoModelShape,
    action: ActionShape,
    *,
    rngs: nnx.Rngs,
    flow: FlowMatching | None = None,
    bins: ActionBins | None = None,
    future_frame_weight: float = 1.0,
) -> VideoActionHead:
    """The head `action.kind` names over the video model: FM takes `flow` (its time distribution and Euler steps),
    AR its fitted `bins` (None: it can train but not sample)."""
    return head_class(action).create(
        video, action, rngs=rngs, flow=flow, bins=bins, future_frame_weight=future_frame_weight
    )


def fit_bins(cfg: Config, actions: Float[np.ndarray, "N A"]) -> ActionBins | None:
    """The bins the configured head tokenises these normalised training actions into (AR), else None (FM)."""
    action = action_shape(cfg)
    return head_class(action).fit_bins(action, actions)


def training_settings(cfg: Config) -> dict:
    """The `finetune` section's settings that are not architecture (not in `action.json`): the flow's time
    distribution (training) and the Euler steps the stage's validation samples with (`finetune.val_flow_steps`)."""
    c = cfg.finetune
    flow = FlowMatching(c.time_beta_a, c.time_beta_b, c.sigma_min, c.val_flow_steps)
    return {"flow": flow, "future_frame_weight": c.future_frame_weight}


def recorded_flow(art: Artifact) -> FlowMatching:
    """The flow settings a policy artifact's manifest records (its `finetune` keys): the time distribution it was
    trained with and its own Euler steps, `finetune.val_flow_steps` (`finetune.flow_steps` in a manifest written
    before the rename: the same steps, then also the default at inference)."""
    ft = art.config.get("finetune", {})
    steps = ft.get("val_flow_steps", ft.get("flow_steps"))
    if steps is None:
        raise ConfigError(
            f"{art.stage}/{art.id}: its manifest's config records neither finetune.val_flow_steps nor "
            "finetune.flow_steps; expected a policy artifact (finetune, finetune_scratch, finetune_visuomotor)"
        )
    d = FlowMatching()
    return FlowMatching(
        ft.get("time_beta_a", d.beta_a), ft.get("time_beta_b", d.beta_b), ft.get("sigma_min", d.sigma_min), int(steps)
    )


def head_from_config(cfg: Config, video: VideoModelShape, seed: int, bins: ActionBins | None = None) -> VideoActionHead:
    """The config's policy over `video`, its parameters initialised from `seed`."""
    return make_head(video, action_shape(cfg), rngs=nnx.Rngs(seed), bins=bins, **training_settings(cfg))


def policy_files(model: VideoActionHead, stats: ActionStats, bpe: BPETokenizer | None) -> dict[str, bytes]:
    files = {
        "params.npz": state_to_npz(nnx.state(model)),
        "model.json": video_shape_to_json(model.video.shape),
        "action.json": model.action.to_json(),
        "action_stats.json": stats.to_json(),
        **model.head_files(),
    }
    if bpe is not None:
        files["text_tokenizer.json"] = bpe.spec.encode()
    return files


def inference_flow(flow: FlowMatching, flow_steps: int = 0, noise: float = 1.0) -> FlowMatching:
    """`flow` with the eval's sampling choices: `flow_steps` Euler steps (0: the policy's own, `flow.steps`) and
    initial-noise scale `noise` (FM; the AR head decodes greedily and reads neither)."""
    if flow_steps < 0:
        raise ConfigError(f"eval.flow_steps: {flow_steps}; expected 0 (the policy's own) or more")
    return dataclasses.replace(flow, steps=flow_steps or flow.steps, noise_scale=noise)


def visuomotor_shape(cfg: Config, image_size: int, text_vocab: int) -> VisuomotorShape:
    """The baseline's architecture from `finetune.visuomotor`, the chunk and the frames it is trained on."""
    action = action_shape(cfg)  # checks the chunk against data.horizon
    v = dataclasses.asdict(cfg.finetune.visuomotor)
    proprio = v.pop("proprio")
    for training_only in ("augment", "shift_pad", "bpe_vocab", "optim", "run"):
        v.pop(training_only)
    try:
        return VisuomotorShape(
            image_size=image_size,
            horizon=action.horizon,
            action_dim=action.action_dim,
            text_vocab=text_vocab,
            proprio_dim=PROPRIO_DIM if proprio else 0,
            **v,
        )
    except ShapeError as e:
        raise ConfigError(str(e)) from None


def visuomotor_head_from_config(cfg: Config, shape: VisuomotorShape, seed: int) -> VisuomotorHead:
    return VisuomotorHead(shape, flow=training_settings(cfg)["flow"], rngs=nnx.Rngs(seed))


def visuomotor_files(model: VisuomotorHead, stats: ActionStats, bpe: BPETokenizer | None) -> dict[str, bytes]:
    """The model's part of a `finetune_visuomotor` artifact: weights (with the proprio statistics), shape, chunk,
    action statistics, and the BPE where the instruction is read through one."""
    files = {
        "params.npz": state_to_npz(nnx.state(model)),
        "visuomotor.json": model.shape.to_json(),
        "action.json": model.action.to_json(),
        "action_stats.json": stats.to_json(),
    }
    if bpe is not None:
        files["text_tokenizer.json"] = bpe.spec.encode()
    return files


def _load_visuomotor(art: Artifact, snapshot_step: int, flow_steps: int, noise: float) -> Policy:
    shape = VisuomotorShape.from_json(art.file("visuomotor.json").read_text())
    flow = inference_flow(recorded_flow(art), flow_steps, noise)
    model = load_npz_model(
        lambda: VisuomotorHead(shape, flow=flow, rngs=nnx.Rngs(0)),
        art.file(weights_name(art, snapshot_step, "eval.snapshot_step")),
    )
    bpe = BPETokenizer(art.file("text_tokenizer.json").read_text()) if shape.text_encoder == "bpe" else None
    stats = ActionStats.from_json(art.file("action_stats.json").read_text())
    return Policy(model, None, stats, TextRows(shape.text_encoder, shape.text_len, bpe), image_size=shape.image_size)


def load_policy(
    store: Store, art: Artifact, *, snapshot_step: int = 0, flow_steps: int = 0, noise: float = 1.0
) -> Policy:
    """The `Policy` of a `finetune`/`finetune_scratch` artifact (its tokenizer is found through its inputs): its
    weights at `snapshot_step` (0: final), sampled with `flow_steps` Euler steps (0: the policy's own,
    `recorded_flow`) from initial noise scaled by `noise` (`inference_flow`); a `finetune_visuomotor` artifact is the
    pixel baseline (no tokenizer)."""
    if "visuomotor.json" in art.files:
        return _load_visuomotor(art, snapshot_step, flow_steps, noise)
    shape = video_shape_from_json(art.file("model.json").read_text())
    action = ActionShape.from_json(art.file("action.json").read_text())
    bins = ActionBins.from_json(art.file("bins.json").read_text()) if "bins.json" in art.files else None
    flow = inference_flow(recorded_flow(art), flow_steps, noise)
    # a training-only weight, kept as recorded so the loaded head is the trained one in every setting
    future_frame_weight = float(art.config.get("finetune", {}).get("future_frame_weight", 1.0))
    model = load_npz_model(
        lambda: make_head(
            shape, action, rngs=nnx.Rngs(0), bins=bins, flow=flow, future_frame_weight=future_frame_weight
        ),
        art.file(weights_name(art, snapshot_step, "eval.snapshot_step")),
    )
    tokenizer = load_tokenizer(store.find(f"tokenizer/{art.manifest['inputs']['tokenizer']}"))
    bpe = BPETokenizer(art.file("text_tokenizer.json").read_text()) if shape.text_encoder == "bpe" else None
    stats = ActionStats.from_json(art.file("action_stats.json").read_text())
    return Policy(model, tokenizer, stats, TextRows(shape.text_encoder, shape.text_len, bpe))


# the config keys a server or a diagnostic takes: the eval's inference knobs
SAMPLING_KEYS = ("eval.flow_steps", "eval.noise")


def sampling_knobs(argv: Sequence[str], prog: str) -> tuple[config_lib.EvalConfig, list[str]]:
    """(the `eval` section with `--eval.flow_steps` / `--eval.noise` applied, the other arguments); any other
    config key is refused (a server or a diagnostic has no plan, so only the sampling knobs mean anything)."""
    for arg in argv:
        key = arg[2:].partition("=")[0] if arg.startswith("--") else ""
        if key == "preset" or ("." in key and key not in SAMPLING_KEYS):
            raise ConfigError(f"{prog}: --{key}: expected only the inference knobs {', '.join(SAMPLING_KEYS)}")
    cfg, rest = config_lib.parse_args(argv)
    return cfg.eval, rest
