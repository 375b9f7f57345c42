"""What each pipeline stage's artifact id covers of the config: exactly what the stage reads, never a runtime part."""

import pytest

from stages import finetune
from stages.pipeline import registered_stages
from vipra_jax import config as C

STAGES = registered_stages()  # every stage of the registry (vipra_jax/registry/stages.py)
TINY = C.preset("tiny")


def _ids(cfg: C.Config) -> dict[str, dict]:
    return {s.name: s.config_of(cfg) for s in STAGES}


def _other(value):
    return (not value) if isinstance(value, bool) else value + 1


def test_no_runtime_key_reaches_any_id():
    runtime = [k for k in C.leaf_keys() if ".runtime." in k]
    assert {"latent.runtime.stream", "tokenizer.runtime.prefetch", "pretrain.runtime.checkpoint_every"} <= set(runtime)
    assert {"finetune.runtime.max_to_keep", "ingest.runtime.prefetch"} <= set(runtime)
    base = _ids(TINY)
    for key in runtime:
        section, _, rest = key.partition(".")
        value = _other(C.to_dict(getattr(TINY, section))["runtime"][rest.partition(".")[2]])
        changed = C.override(TINY, {key: value})
        assert changed != TINY and _ids(changed) == base, key
        assert C.hashed(changed, ("data", "ingest")) == C.hashed(TINY, ("data", "ingest")), key  # vipra ingest's


@pytest.mark.parametrize(
    "key, value, moves",
    [
        # Scratch builds pretrain's architecture, nothing else of that section (nor the LAM beyond its codebook)
        ("pretrain.optim.lr", 0.5, {"pretrain"}),
        ("pretrain.run.steps", 7, {"pretrain"}),
        ("pretrain.eval_windows", 8, {"pretrain"}),
        ("pretrain.model.depth", 3, {"pretrain", "finetune_scratch"}),
        ("pretrain.model.text_encoder", "bpe", {"pretrain", "finetune_scratch"}),
        ("latent.optim.lr", 0.5, {"latent"}),
        ("latent.model.dim", 48, {"latent"}),
        ("latent.model.codebook_size", 16, {"latent", "finetune_scratch"}),
        # labelling reads its batch size; the LAM is trained without it
        ("latent.label_batch", 8, {"labels", "demo_labels"}),
        ("tokenizer.token_batch", 32, {"tokenizer", "image_tokens", "demo_image_tokens"}),
        ("tokenizer.model.channels", 16, {"tokenizer"}),
        # the data section reaches the stages that read the field
        (
            "data.horizon",
            12,
            {"videos", "demos", "labels", "demo_labels", "pretrain", "finetune", "finetune_scratch"}
            | {"finetune_visuomotor"},
        ),
        ("data.image_size", 32, {"videos", "demos", "latent", "tokenizer", "eval", "eval_scratch", "eval_visuomotor"}),
        ("data.jpeg_quality", 80, {"videos", "demos"}),
        # the token policies' optimiser, run, head and augmentation flag; the baseline has its own
        ("finetune.optim.lr", 0.5, {"finetune", "finetune_scratch"}),
        ("finetune.run.log_every", 2, {"finetune", "finetune_scratch"}),  # metrics.jsonl rows are payload
        ("finetune.model.head", "ar", {"finetune", "finetune_scratch"}),
        ("finetune.augment", True, {"finetune", "finetune_scratch"}),
        # what every FM policy shares: the demos, the chunk, the flow
        ("finetune.num_demos", 2, {"finetune", "finetune_scratch", "finetune_visuomotor"}),
        ("finetune.model.action_chunk", 7, {"finetune", "finetune_scratch", "finetune_visuomotor"}),
        # the validation's Euler steps are the policy artifact's (its eval.json); inference's are the eval's only
        ("finetune.val_flow_steps", 20, {"finetune", "finetune_scratch", "finetune_visuomotor"}),
        ("eval.flow_steps", 4, {"eval", "eval_scratch", "eval_visuomotor"}),
        ("eval.noise", 0.0, {"eval", "eval_scratch", "eval_visuomotor"}),
        ("eval.execute_steps", 14, {"eval", "eval_scratch", "eval_visuomotor"}),
        # the baseline's own part reaches its id only
        ("finetune.visuomotor.proprio", True, {"finetune_visuomotor"}),
        ("finetune.visuomotor.widths", (8, 16, 32), {"finetune_visuomotor"}),
        ("finetune.visuomotor.run.steps", 7, {"finetune_visuomotor"}),
        ("finetune.visuomotor.optim.lr", 0.5, {"finetune_visuomotor"}),
        ("finetune.init", "scratch", {"finetune", "finetune_scratch"}),
        # the token policies' pixel encoder: on, it moves their ids only; its layout, while it is off, none
        ("finetune.model.pixel_encoder", "resnet", {"finetune", "finetune_scratch"}),
        ("finetune.model.pixel_widths", (8, 16, 32), set()),
        ("finetune.model.pixel_tokens", 2, set()),  # the baseline's stage is its one value
        # pixel tokens in pretraining: on, the pretrain id moves (and, through it, the ViPRA chain's); Scratch never
        # reads them; their layout, while off, moves no id
        ("pretrain.model.pixel_encoder", "resnet", {"pretrain"}),
        ("pretrain.model.pixel_widths", (8, 16, 32), set()),
        ("pretrain.model.pixel_tokens", 2, set()),
        ("eval.episodes", 3, {"eval", "eval_scratch", "eval_visuomotor"}),
    ],
)
def test_a_key_moves_exactly_the_ids_of_the_stages_that_read_it(key, value, moves):
    base, changed = _ids(TINY), _ids(C.override(TINY, {key: value}))
    assert {name for name in base if changed[name] != base[name]} == moves


def test_the_scratch_id_holds_the_video_model_shape_and_not_pretrain_training():
    got = finetune.FINETUNE_SCRATCH.config_of(TINY)
    # every video-model field but pretraining's pixel tokens (a Scratch policy's own are finetune.model's)
    model = {k: v for k, v in C.to_dict(TINY.pretrain.model).items() if not k.startswith("pixel_")}
    assert set(got["pretrain"]) == {"model"} and got["pretrain"]["model"] == model
    on = C.override(TINY, {"pretrain.model.pixel_encoder": "resnet", "pretrain.model.pixel_widths": (8, 16, 32)})
    assert finetune.FINETUNE_SCRATCH.config_of(on) == got
    assert got["latent"] == {"model": {"codebook_size": 8, "code_grid": 2}}
    # less the options whose off value keeps them out of every id (config._OFF_SWITCHES)
    off = ("runtime", "visuomotor", "augment_tokens")
    assert set(got["finetune"]) == {f for f in C.to_dict(TINY.finetune) if f not in off}
    assert "image_tokens" not in got["finetune"]["model"]
    blank = C.override(TINY, {"finetune.model.image_tokens": "blank", "finetune.augment_tokens": False})
    assert finetune.FINETUNE_SCRATCH.config_of(blank)["finetune"]["model"]["image_tokens"] == "blank"
    assert finetune.FINETUNE_SCRATCH.config_of(blank)["finetune"]["augment_tokens"] is False
    assert got["data"] == {"horizon": 14, "action_dim": 7}
