"""The stage registry: every pipeline stage as one entry, in pipeline order, the one source of every stage list.

`stages/pipeline.py` builds a chain by walking `STAGES` (an entry is built when the config's `finetune.init` is in
its `chains`, each input wired from the stage that produces it), the store names `make_target` when an artifact
is missing (`vipra_jax/artifacts.py`, MAKE_TARGET), `tests/test_stage_ids.py` checks every registered stage, and
tests/test_stage_registry.py checks that the Makefile has each make target and that the table in docs/stages.md
lists exactly these stages with their module, schema and resumability. Adding a stage is its module (the `Stage`)
and one entry here; tests/test_stage_registry.py registers a toy one.

Data only (no numpy, no jax): the store layer reads it (docs/architecture.md).
"""

from __future__ import annotations

from dataclasses import dataclass

CHAINS = ("pretrained", "scratch", "visuomotor")  # the values of `finetune.init`, one chain each


@dataclass(frozen=True)
class StageEntry:
    """One stage.

    name: the `Stage`'s name (its artifact directory); module, attr: where the `Stage` is (`stages.collect`,
      `VIDEOS`); make_target: the make command that builds it (what an error about a missing artifact names);
    chains: the `finetune.init` values whose chain (`stages.pipeline.build_chain`) builds it; role: its key in the
      chain's result (default: its name), so the three policies are all `policy` and their evaluations `eval`.
    """

    name: str
    module: str
    attr: str
    make_target: str
    chains: tuple[str, ...] = ()
    role: str = ""


_TRUNK = ("pretrained", "scratch")  # the token policies' chains, which share the data and the image tokenizer
_VIDEO = ("pretrained",)  # what only pretraining reads: the LAM, its labels, the videos' image tokens

STAGES: tuple[StageEntry, ...] = (
    StageEntry("videos", "stages.collect", "VIDEOS", "data", _TRUNK),
    StageEntry("demos", "stages.collect", "DEMOS", "data", CHAINS),
    StageEntry("latent", "stages.latent", "LATENT", "latent", _VIDEO),
    StageEntry("labels", "stages.latent", "LABELS", "latent", _VIDEO),
    StageEntry("demo_labels", "stages.latent", "DEMO_LABELS", "latent"),
    StageEntry("tokenizer", "stages.tokenizer", "TOKENIZER", "tokenizer", _TRUNK),
    StageEntry("image_tokens", "stages.tokenizer", "IMAGE_TOKENS", "tokenizer", _VIDEO),
    StageEntry("demo_image_tokens", "stages.tokenizer", "DEMO_IMAGE_TOKENS", "tokenizer", _TRUNK),
    StageEntry("pretrain", "stages.pretrain", "PRETRAIN", "pretrain", ("pretrained",)),
    StageEntry("finetune", "stages.finetune", "FINETUNE", "finetune", ("pretrained",), "policy"),
    StageEntry(
        "finetune_scratch",
        "stages.finetune",
        "FINETUNE_SCRATCH",
        "finetune ARGS='--finetune.init scratch'",
        ("scratch",),
        "policy",
    ),
    StageEntry(
        "finetune_visuomotor",
        "stages.visuomotor",
        "FINETUNE_VISUOMOTOR",
        "finetune ARGS='--finetune.init visuomotor'",
        ("visuomotor",),
        "policy",
    ),
    StageEntry("eval", "stages.evaluate", "EVAL", "eval", ("pretrained",), "eval"),
    StageEntry(
        "eval_scratch", "stages.evaluate", "EVAL_SCRATCH", "eval ARGS='--finetune.init scratch'", ("scratch",), "eval"
    ),
    StageEntry(
        "eval_visuomotor",
        "stages.evaluate",
        "EVAL_VISUOMOTOR",
        "eval ARGS='--finetune.init visuomotor'",
        ("visuomotor",),
        "eval",
    ),
    StageEntry("report", "stages.evaluate", "REPORT", "report"),
    StageEntry("ablations", "stages.evaluate", "ABLATIONS", "ablations"),
)


def make_targets(entries: tuple[StageEntry, ...] = STAGES) -> dict[str, str]:
    """Stage name -> the make command that builds it."""
    return {e.name: e.make_target for e in entries}


def chain(init: str, entries: tuple[StageEntry, ...] = STAGES) -> tuple[StageEntry, ...]:
    """The entries a `finetune.init` chain builds, in pipeline order."""
    if init not in CHAINS:
        raise ValueError(f"finetune.init: expected one of {CHAINS}, got {init!r}")
    return tuple(e for e in entries if init in e.chains)


def check(entries: tuple[StageEntry, ...]) -> None:
    """One line naming the entry for a registry that cannot be walked: a duplicate name, an unknown chain."""
    names = [e.name for e in entries]
    dup = sorted({n for n in names if names.count(n) > 1})
    if dup:
        raise ValueError(f"stage registry: STAGES names {dup} more than once")
    for e in entries:
        bad = [c for c in e.chains if c not in CHAINS]
        if bad:
            raise ValueError(f"stage registry: STAGES {e.name}.chains: {bad} are not chains; expected some of {CHAINS}")


check(STAGES)
