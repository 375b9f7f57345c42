"""Reading the token artifacts: an `image_tokens` artifact's per-episode tokens, and one pretraining source (its
`videos`, `labels` and `image_tokens` artifacts) as aligned per-episode arrays, checked to belong together; and, for
pretraining with pixel tokens, the same episodes' frames.
"""

from __future__ import annotations

from collections.abc import Mapping

import numpy as np

from vipra_jax.artifacts import Artifact
from vipra_jax.config import ConfigError
from vipra_jax.data.mcap_io import episode_paths, iter_episodes, read_episode_meta
from vipra_jax.models.vq_tokenizer import TokenizerShape


def load_tokens(art: Artifact) -> tuple[TokenizerShape, dict[str, np.ndarray]]:
    """An `image_tokens` artifact: (tokenizer shape, {episode file relative to its dataset: int32 [T, N]})."""
    with np.load(art.file("tokens.npz")) as z:
        tokens = {k: z[k] for k in z.files}
    return TokenizerShape.from_json(art.file("tokenizer.json").read_text()), tokens


def load_token_corpus(inputs: Mapping[str, Artifact], suffix: str = ""):
    """Per video episode of one source: image tokens [T, N], latent labels [T, H, C], instruction; plus the shapes
    they imply. `suffix` "_2" reads the second source (`videos_2`, `labels_2`, `image_tokens_2`)."""
    role = lambda r: r + suffix  # noqa: E731
    videos, labels_art = inputs[role("videos")], inputs[role("labels")]
    for r in (role("image_tokens"), role("labels")):
        made_from = inputs[r].manifest["inputs"].get("videos")
        if made_from != videos.id:
            raise ConfigError(
                f"--input {r}: {inputs[r].stage}/{inputs[r].id} was made from videos/{made_from}, "
                f"not from the videos/{videos.id} given"
            )
    tokens_art = inputs[role("image_tokens")]
    if "tokenizer" in inputs and tokens_art.manifest["inputs"]["tokenizer"] != inputs["tokenizer"].id:
        raise ConfigError(
            f"--input {role('image_tokens')}: {tokens_art.id} was made by another tokenizer than "
            f"tokenizer/{inputs['tokenizer'].id}"
        )
    if suffix and labels_art.manifest["inputs"].get("lam") != inputs["labels"].manifest["inputs"].get("lam"):
        raise ConfigError(f"--input {role('labels')}: {labels_art.id} was labelled by another latent model than labels")
    tok_shape, tokens = load_tokens(tokens_art)
    with np.load(labels_art.file("labels.npz")) as z:
        labels = {k: z[k] for k in z.files}
    names, tok, lab, instructions = [], [], [], []
    for path in episode_paths(videos.path / "episodes"):
        key = str(path.relative_to(videos.path))
        meta, steps = read_episode_meta(path)
        for what, table, art in (("image tokens", tokens, tokens_art), ("labels", labels, labels_art)):
            if key not in table:
                raise ConfigError(
                    f"{art.path}: has no {what} for {key} of videos/{videos.id}; rebuild it from these videos"
                )
            if len(table[key]) != steps:
                raise ConfigError(f"{art.path}: {what} for {key}: {len(table[key])} steps, the episode has {steps}")
        names.append(f"{videos.id}/{key}" if suffix else key)
        tok.append(tokens[key])
        lab.append(labels[key])
        instructions.append(meta.instruction)
    if "codebook_size" not in labels_art.metrics:
        raise ConfigError(
            f"--input {role('labels')}: {labels_art.id} does not name its codebook size (labels schema "
            f"{labels_art.manifest['schema_version']} < 3); rebuild it with make latent"
        )
    latent_codes = int(labels_art.metrics["codebook_size"])
    return names, tok, lab, instructions, tok_shape, latent_codes


def load_corpus_frames(inputs: Mapping[str, Artifact], suffix: str = "") -> list[np.ndarray]:
    """The frames of every video episode of one source (`videos` + `suffix`), uint8 [T, H, W, 3], in
    `load_token_corpus`'s order: what `pretrain.model.pixel_encoder resnet` reads beside the tokens. Each episode's
    frames are one array, held once (the windows index into it)."""
    videos = inputs["videos" + suffix]
    return [ep.frames for ep in iter_episodes(episode_paths(videos.path / "episodes"))]
