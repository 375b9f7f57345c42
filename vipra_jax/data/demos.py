"""The demonstrations a policy is finetuned on: a `demos` artifact's training and validation files, and their image
tokens (from the matching `demo_image_tokens`), actions, instructions and, where asked, frames."""

from __future__ import annotations

import json
from collections.abc import Collection, Mapping, Sequence

import numpy as np

from vipra_jax.artifacts import Artifact
from vipra_jax.config import ConfigError
from vipra_jax.data import episode_paths, read_episodes
from vipra_jax.data.token_corpus import load_tokens
from vipra_jax.data.token_windows import TokenWindows
from vipra_jax.models.batch import Text


def demo_files(demos: Artifact, num_demos: int) -> tuple[list[str], list[str]]:
    """(training, validation) episode files of a `demos` artifact, relative to it: the first `num_demos` training
    demos (0: all of them) and every validation demo. A demo's split is its `index.json` row's `split`; rows
    without one (ingested demos) are training demos."""
    paths = [str(p.relative_to(demos.path)) for p in episode_paths(demos.path / "episodes")]
    index = demos.path / "index.json"
    split = {r["file"]: r.get("split", "train") for r in json.loads(index.read_text())} if index.exists() else {}
    unknown = sorted({s for s in split.values()} - {"train", "val"})
    if unknown:
        raise ConfigError(f"{index}: split {unknown[0]!r}; expected 'train' or 'val'")
    train = [p for p in paths if split.get(p, "train") == "train"]
    val = [p for p in paths if split.get(p) == "val"]
    if num_demos > len(train):
        raise ConfigError(
            f"finetune.num_demos: {num_demos} training demos asked, but demos/{demos.id} has {len(train)} "
            "(collect more with --collect.demo_episodes, or lower finetune.num_demos)"
        )
    return (train[:num_demos] if num_demos else train), val


def load_demos(inputs: Mapping[str, Artifact], files: list[str], with_frames: Collection[str] = ()):
    """(image tokens [T, N], actions [T, A], instructions, frames uint8 [T, H, W, 3] or None) of these episode files
    of the `demos` input; frames are kept only for the files in `with_frames`."""
    demos = inputs["demos"]
    _, tokens = load_tokens(inputs["demo_image_tokens"])
    tok, act, instr, frames = [], [], [], []
    for key in files:
        path = demos.path / key
        (ep,) = read_episodes([path])
        if ep.actions is None:
            raise ConfigError(f"{path}: a demo without actions; finetuning needs the demos artifact (make data)")
        if key not in tokens:
            raise ConfigError(f"{inputs['demo_image_tokens'].path}: no image tokens for {key}")
        tok.append(tokens[key])
        act.append(ep.actions)
        instr.append(ep.meta.instruction)
        frames.append(ep.frames if key in with_frames else None)
    return tok, act, instr, frames


def demo_windows(
    loaded: tuple[list, list, list, list],
    names: Sequence[str],
    ids: Sequence[int],
    instruction_rows: np.ndarray,
    text: Text,
    horizon: int,
    action_chunk: int,
    pixels: bool = False,
) -> TokenWindows:
    """The finetuning windows of demos `ids` of `load_demos(inputs, names)`'s output (`loaded`): image tokens,
    instruction rows, action chunks of `action_chunk`, and the frames too where `pixels` (augmentation)."""
    tokens, actions, _, frames = loaded
    return TokenWindows(
        [tokens[i] for i in ids],
        None,
        instruction_rows[list(ids)],
        horizon,
        text,
        [names[i] for i in ids],
        actions=[actions[i] for i in ids],
        action_chunk=action_chunk,
        images=[frames[i] for i in ids] if pixels else None,
    )


def load_pixel_demos(demos: Artifact, files: Sequence[str], with_proprio: bool):
    """(frames uint8 [T, H, W, 3], actions [T, A], proprio [T, P] or None, instructions) of these episode files of
    a `demos` artifact, for a policy that reads pixels (no image tokens); proprio is kept only `with_proprio`, and
    then every demo must carry it."""
    frames, act, proprio, instr = [], [], [], []
    for key in files:
        path = demos.path / key
        (ep,) = read_episodes([path])
        if ep.actions is None:
            raise ConfigError(f"{path}: a demo without actions; finetuning needs the demos artifact (make data)")
        if with_proprio and ep.proprio is None:
            raise ConfigError(
                f"{path}: a demo without proprio, but finetune.visuomotor.proprio is true (set it false, or use "
                "demos that record /proprio)"
            )
        frames.append(ep.frames)
        act.append(ep.actions)
        proprio.append(ep.proprio if with_proprio else None)
        instr.append(ep.meta.instruction)
    return frames, act, (proprio if with_proprio else None), instr
