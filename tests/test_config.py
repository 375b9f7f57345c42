import dataclasses
import json
from pathlib import Path

import pytest

from vipra_jax import config as C
from vipra_jax import presets


def test_presets_build_and_differ():
    tiny, small, paper = (C.preset(n) for n in ("tiny", "small", "paper"))
    assert (tiny.preset, small.preset, paper.preset) == ("tiny", "small", "paper")
    assert tiny.latent.model.dim < small.latent.model.dim < paper.latent.model.dim
    assert tiny.pretrain.model.width < small.pretrain.model.width < paper.pretrain.model.width
    # demos: training + validation-only, and exactly the training ones are finetuned on
    for cfg, split in ((tiny, (4, 2)), (small, (100, 20)), (paper, (100, 20))):
        assert (cfg.collect.demo_episodes, cfg.collect.val_demo_episodes) == split
        assert cfg.finetune.num_demos == split[0] and cfg.finetune.model.action_chunk == cfg.data.horizon == 14
    # the official finetune loader augments (img_aug); tiny stays fast without it
    assert (tiny.finetune.augment, small.finetune.augment, paper.finetune.augment) == (False, True, True)


def test_paper_preset_carries_published_hyperparameters():
    lat = C.preset("paper").latent
    m = lat.model
    # laq/configs/config.py of the official code (docs/sources.md §1)
    assert (m.dim, m.patch_size, m.enc_depth, m.dec_depth, m.heads, m.dim_head) == (768, 14, 6, 8, 16, 64)
    assert (m.codebook_size, m.quant_dim, m.code_grid**2) == (8, 32, 16)
    assert (lat.optim.lr, lat.run.batch_size, lat.run.steps, lat.optim.max_grad_norm) == (1e-4, 18, 300_000, 6.0)
    assert (lat.flow_kickin_step, lat.flow_warmup_steps, lat.flow_weight, lat.lpips_weight) == (
        60_000,
        10_000,
        0.1,
        0.5,
    )
    pre = C.preset("paper").pretrain
    assert (pre.optim.lr, pre.run.batch_size, pre.latent_action_weight, pre.latent_state_weight, pre.text_weight) == (
        4e-5,
        320,
        0.48,
        0.48,
        0.02,
    )
    ft = C.preset("paper").finetune
    assert (ft.optim.lr, ft.run.batch_size, ft.val_flow_steps, ft.time_beta_a, ft.time_beta_b) == (
        4e-4,
        512,
        10,
        1.5,
        1.0,
    )
    assert (ft.run.steps, ft.num_demos, C.preset("paper").collect.demo_episodes) == (12_000, 100, 100)  # SIMPLER
    assert C.preset("paper").data.horizon == 14


def test_configs_are_frozen():
    cfg = C.preset("tiny")
    with pytest.raises(dataclasses.FrozenInstanceError):
        cfg.latent.optim.lr = 1.0


def test_cli_overrides_preset_then_keys():
    cfg, rest = C.parse_args(
        [
            "--preset",
            "small",
            "--latent.optim.lr",
            "3e-4",
            "--finetune.model.future_frame_loss=false",
            "--pretrain.model.depth",
            "12",
            "--collect.tasks",
            "stack_cube,carrot_on_plate",
            "--seed",
            "3",
        ]
    )
    assert cfg.preset == "small"
    assert cfg.latent.optim.lr == 3e-4 and cfg.pretrain.model.depth == 12  # depth 3 keys
    assert cfg.latent.model.dim == C.preset("small").latent.model.dim  # untouched keys keep the preset's values
    assert cfg.latent.optim.warmup_steps == C.preset("small").latent.optim.warmup_steps  # ... also beside the changed
    assert cfg.finetune.model.future_frame_loss is False
    assert cfg.collect.tasks == ("stack_cube", "carrot_on_plate")
    assert rest == ["--seed", "3"]


def test_preset_applies_before_overrides_wherever_it_appears():
    cfg, _ = C.parse_args(["--latent.run.steps", "7", "--preset", "small"])
    assert cfg.preset == "small" and cfg.latent.run.steps == 7


def test_int_accepts_underscores_and_float_accepts_ints():
    cfg = C.override(C.preset("tiny"), {"latent.run.steps": "120_000", "latent.optim.lr": 1})
    assert cfg.latent.run.steps == 120_000 and cfg.latent.optim.lr == 1.0 and isinstance(cfg.latent.optim.lr, float)


@pytest.mark.parametrize(
    "key,value,fragment",
    [
        ("latnt.lr", "1", "latnt.lr: unknown key (did you mean latent.optim.lr?)"),
        ("latent.lrr", "1", "latent.lrr: unknown key (did you mean latent.optim.lr?)"),
        # the old flat keys find their new depth
        ("latent.lr", "1", "latent.lr: unknown key (did you mean latent.optim.lr?)"),
        ("pretrain.depth", "1", "pretrain.depth: unknown key (did you mean pretrain.model.depth?)"),
        ("latent.stream", "1", "latent.stream: unknown key (did you mean latent.runtime.stream?)"),
        ("finetune.head", "ar", "finetune.head: unknown key (did you mean finetune.model.head?)"),
        ("pretrain.model.dpth", "1", "pretrain.model.dpth: unknown key (did you mean pretrain.model.depth?)"),
        # a key that left the schema names where its job went (issue 40: inference steps are the eval's)
        (
            "finetune.flow_steps",
            "20",
            "finetune.flow_steps: no longer a key; it became eval.flow_steps (Euler steps at inference: the eval's, "
            "the server's) and finetune.val_flow_steps (the finetune validation's)",
        ),
        ("finetune.val_flow_steps", "0", "finetune.val_flow_steps: 0; expected at least 1"),
        (
            "latent.frames.x",
            "1",
            "latent.frames.x: unknown key (did you mean latent.frames?); latent.frames is a value",
        ),
        ("latent", "1", "latent: expected a dotted key like latent.<field>"),
        ("latent.model", "1", "latent.model: expected a dotted key like latent.model.<field>"),
        ("latent.optim.lr", "fast", "latent.optim.lr: expected float, got 'fast'"),
        ("latent.run.steps", "3.5", "latent.run.steps: expected int, got '3.5'"),
        ("latent.run.steps", True, "latent.run.steps: expected int, got True"),
        ("finetune.model.future_frame_loss", "maybe", "finetune.model.future_frame_loss: expected bool"),
        ("latent.lpips_net", "resnet", "latent.lpips_net: expected one of 'alex', 'vgg'"),
        ("data.camera", 3, "data.camera: expected str, got 3"),
    ],
)
def test_bad_keys_and_types_are_refused_with_the_key(key, value, fragment):
    with pytest.raises(C.ConfigError) as e:
        C.override(C.preset("tiny"), {key: value})
    assert fragment in str(e.value)


def test_unknown_preset_and_missing_value():
    with pytest.raises(C.ConfigError, match="preset: unknown preset 'huge'"):
        C.parse_args(["--preset", "huge"])
    with pytest.raises(C.ConfigError, match="latent.optim.lr: missing value"):
        C.parse_args(["--latent.optim.lr"])


def test_dict_round_trip_through_json():
    cfg, _ = C.parse_args(
        [
            "--preset",
            "small",
            "--pretrain.model.depth",
            "3",
            "--latent.runtime.stream",
            "true",
            "--eval.tasks",
            "stack_cube",
        ]
    )
    back = C.from_dict(json.loads(json.dumps(C.to_dict(cfg))))
    assert back == cfg and back.pretrain.model.depth == 3 and back.latent.runtime.stream is True
    # a manifest's config: only some parts, runtime left out; the rest comes from the preset
    part = C.from_dict(json.loads(json.dumps({"preset": "small", **C.hashed(cfg, ["pretrain.model", "eval"])})))
    assert part.pretrain.model == cfg.pretrain.model and part.eval == cfg.eval
    assert part.latent == C.preset("small").latent


def test_from_dict_refuses_unknown_sections_and_fields():
    d = C.to_dict(C.preset("tiny"))
    d["pretrain"]["model"]["widht"] = 3
    with pytest.raises(
        C.ConfigError, match=r"pretrain\.model\.widht: unknown key \(did you mean pretrain\.model\.width\?\)"
    ):
        C.from_dict(d)
    with pytest.raises(C.ConfigError, match="trainer: unknown key"):
        C.from_dict({"preset": "tiny", "trainer": {}})
    with pytest.raises(C.ConfigError, match="latent.model: expected a mapping of fields, got 3"):
        C.from_dict({"latent": {"model": 3}})
    with pytest.raises(C.ConfigError, match="latent.frames: expected int, got"):
        C.from_dict({"latent": {"frames": {"a": 1}}})


def test_cpu_preset_runs_native_physics_and_evaluates_96_episodes_per_task_and_variant():
    cfg = C.preset("cpu")
    assert cfg.physics.backend == "native" and C.preset("small").physics.backend == "mjx"
    assert cfg.eval.episodes * cfg.eval.seeds == 96 and set(cfg.eval.variants) == {"grid", "held_out"}
    c = cfg.collect
    actionless = len(C.SIMPLER_TASKS) * (c.video_episodes_per_task + c.hand_episodes_per_task) + c.play_episodes
    assert actionless >= 300 and c.demo_episodes == cfg.finetune.num_demos == 100
    assert cfg.latent.max_codebook_update_step < cfg.latent.run.steps


# ---------------------------------------------------------------------------------------------- the nested layout
# Where the fields of the flat layout (one dataclass per section, tests/presets_flat_layout.json) went.
MOVED = {
    "latent": {
        "model": "patch_size dim vit_depth vit_heads vit_registers enc_depth dec_depth heads dim_head peg quant_dim "
        "codebook_size code_grid",
        "optim": "lr warmup_steps weight_decay max_grad_norm",
        "run": "steps batch_size fsdp log_every",
        "runtime": "stream prefetch checkpoint_every max_to_keep",
    },
    "tokenizer": {
        "model": "levels channels downsample res_blocks patch",
        "optim": "lr warmup_steps weight_decay max_grad_norm",
        "run": "steps batch_size log_every",
        "runtime": "stream prefetch checkpoint_every max_to_keep",
    },
    "pretrain": {
        "model": "width depth heads kv_heads mlp_dim rope_theta dtype scan_layers remat "
        "text_encoder text_len bpe_vocab future_frame latent_actions latent_chunk",
        "optim": "lr warmup_steps weight_decay max_grad_norm",
        "run": "steps batch_size fsdp log_every",
        "runtime": "checkpoint_every max_to_keep",
    },
    "finetune": {
        "model": "head action_chunk action_attention bins future_frame_loss dropout",
        "optim": "lr warmup_steps weight_decay max_grad_norm",
        "run": "steps batch_size fsdp log_every",
        "runtime": "checkpoint_every max_to_keep",
    },
    "ingest": {"runtime": "prefetch"},
}


# Keys the flat layout did not have, at the values the code used for them then.
def _leaves(d: dict, prefix: str = "") -> dict:
    out = {}
    for k, v in d.items():
        out.update(_leaves(v, f"{prefix}{k}.") if isinstance(v, dict) else {f"{prefix}{k}": v})
    return out


ADDED = {
    **{
        f"{s}.optim.{k}": v
        for s in ("latent", "tokenizer", "pretrain", "finetune")
        for k, v in (("b1", 0.9), ("b2", 0.999))
    },
    "pretrain.model.head_dim": 0,  # TransformerShape's defaults
    "pretrain.model.norm_eps": 1e-5,
    "tokenizer.run.fsdp": 1,  # the tokenizer stage passed fsdp=1
    "latent.model.decoder_context": "clip",  # added after the move, its default the official decoder
    "latent.max_static_agreement": 0.8,  # added after the flat layout: the motion-blindness gate
    # budget snapshots (none) and the eval-time knobs and funnel tests (issue 35), at the behaviour before them
    **{f"{s}.run.snapshot_steps": [] for s in ("latent", "tokenizer", "pretrain", "finetune")},
    "eval.snapshot_step": 0,
    "finetune.pretrain_step": 0,
    "finetune.train_seed": -1,  # the chain's --seed
    "finetune.augment_frames": "each",  # the official loader: every image its own augmentation draw
    "finetune.augment_style": "official",
    "finetune.augment_shift_pad": 4,
    "finetune.augment_tokens": True,  # the official loader: the tokens of the augmented frames
    "finetune.model.image_tokens": "read",  # the paper's prefix: the frames' tokens
    "eval.flow_steps": 0,
    "eval.noise": 1.0,
    "eval.reach_distance": 0.03,
    "eval.lift_height": 0.02,
    "eval.expert_actions": False,
    # the visuomotor baseline's part (docs/baseline.md), added after the flat layout: its schema defaults
    **{f"finetune.visuomotor.{k}": v for k, v in _leaves(C.to_dict(C.VisuomotorConfig())).items()},
    # added after the flat layout, their defaults the official LAM (docs/latent_actions.md); the decoder gate
    "latent.model.time_padding": "zeros",
    "latent.model.quantize_delta": False,
    "latent.model.residual_decoder": False,
    "latent.changed_pixel_weight": 0.0,
    "latent.pixel_loss": "l1",
    "latent.berhu_threshold": 0.05,
    "latent.max_l1_over_copy": 1.0,
    "latent.min_shuffled_l1_ratio": 1.1,
    "latent.on_decoder_gate": "warn",
    # the attention kernel (issue 39), its default the call the models always made
    "pretrain.model.attention": "xla",
    "latent.model.attention": "xla",
    # the token policies' pixel encoder (issue 35), off by default; its layout fields at their schema defaults
    **{
        f"finetune.model.{k}": v for k, v in _leaves(C.to_dict(C.ActionModelConfig())).items() if k.startswith("pixel_")
    },
    # pixel tokens in pretraining (issue 35), off by default; their layout fields at their schema defaults
    **{f"pretrain.model.{k}": v for k, v in _leaves(C.to_dict(C.VideoModelConfig())).items() if k.startswith("pixel_")},
    # LAOM-style action supervision of the LAM (issue 36), off by default
    "latent.action_weight": 0.0,
    "latent.action_demos": 1.0,
    "latent.action_batch_size": 4,
    "latent.action_hidden": 0,
}


# Values changed on purpose since the flat layout was recorded: {preset: {key: value}}.
# The LAM that carries the motion (docs/latent_actions.md) is the default of tiny, cpu and small; paper keeps the
# official layout.
_MOTION_LAM = {
    "latent.model.time_padding": "none",
    "latent.model.quantize_delta": True,
    "latent.model.residual_decoder": True,
    "latent.model.decoder_context": "previous",
    "latent.pixel_loss": "berhu",
}
# the token policies' (and pretraining's) pixel encoder in the baseline's layout (off: no id moves)
_PIXEL_SMALL_SHAPE = {
    f"{part}.model.{k}": v
    for part in ("finetune", "pretrain")
    for k, v in (
        ("pixel_widths", [32, 64, 128, 256]),
        ("pixel_blocks", 2),
        ("pixel_groups", 8),
        ("pixel_keypoints", 32),
    )
}
_BASELINE_SMALL_SHAPE = {
    **_PIXEL_SMALL_SHAPE,
    "finetune.visuomotor.widths": [32, 64, 128, 256],
    "finetune.visuomotor.blocks": 2,
    "finetune.visuomotor.groups": 8,
    "finetune.visuomotor.keypoints": 32,
    "finetune.visuomotor.feature_dim": 256,
    "finetune.visuomotor.denoiser_width": 256,
    "finetune.visuomotor.denoiser_blocks": 3,
}
CHANGED = {
    "tiny": {
        "physics.backend": "native",
        **_MOTION_LAM,
        "latent.pixel_loss": "mse",
    },  # MuJoCo C: MJX's compiles were most of the tiny chain
    "small": {
        "eval.record_per_batch": 8,  # two eval batches of 960 recorded 8 episodes for a 16-episode montage
        **_MOTION_LAM,
        **_BASELINE_SMALL_SHAPE,
        "finetune.visuomotor.optim.lr": 3e-4,
        "finetune.visuomotor.optim.warmup_steps": 200,
        "finetune.visuomotor.optim.weight_decay": 1e-6,
        "finetune.visuomotor.run.batch_size": 128,
        "finetune.visuomotor.run.steps": 5000,
        "finetune.visuomotor.run.log_every": 100,
        # re-sized for one lease (issue 35, item 4): 6000 finetune steps with budget snapshots, pixel tokens in
        # the policy and in pretraining
        "finetune.run.steps": 6000,
        "finetune.run.snapshot_steps": [1000, 3000],
        "finetune.model.pixel_encoder": "resnet",
        "pretrain.model.pixel_encoder": "resnet",
    },
    "cpu": {
        **_MOTION_LAM,
        **{
            f"{part}.model.{k}": v
            for part in ("finetune", "pretrain")
            for k, v in (("pixel_widths", [16, 32, 64]), ("pixel_stem_stride", 2), ("pixel_groups", 8))
        },
        "finetune.visuomotor.widths": [16, 32, 64],
        "finetune.visuomotor.stem_stride": 2,
        "finetune.visuomotor.groups": 8,
        "finetune.visuomotor.feature_dim": 128,
        "finetune.visuomotor.denoiser_width": 128,
        "finetune.visuomotor.optim.warmup_steps": 50,
        "finetune.visuomotor.run.batch_size": 32,
        "finetune.visuomotor.run.steps": 1000,
        "finetune.visuomotor.run.log_every": 50,
    },
    "paper": {
        **_BASELINE_SMALL_SHAPE,
        "finetune.visuomotor.optim.warmup_steps": 500,
        "finetune.visuomotor.optim.weight_decay": 1e-6,
        "finetune.visuomotor.run.batch_size": 256,
        "finetune.visuomotor.run.steps": 12000,
        "finetune.visuomotor.run.log_every": 100,
    },
}


# Flat keys renamed since: the inference steps became the eval's (issue 40); the finetune keeps its validation's.
RENAMED = {"finetune.flow_steps": "finetune.val_flow_steps"}


def _new_key(section: str, name: str) -> str:
    if f"{section}.{name}" in RENAMED:
        return RENAMED[f"{section}.{name}"]
    part = next((p for p, names in MOVED.get(section, {}).items() if name in names.split()), None)
    return f"{section}.{part}.{name}" if part else f"{section}.{name}"


@pytest.mark.parametrize("name", ["tiny", "cpu", "small", "paper"])
def test_every_preset_keeps_every_value_of_the_flat_layout(name):
    flat = json.loads((Path(__file__).parent / "presets_flat_layout.json").read_text())[name]
    want = {"preset": flat.pop("preset"), **ADDED}
    for section, fields in flat.items():
        want.update({_new_key(section, k): v for k, v in fields.items()})
    want.update(CHANGED.get(name, {}))
    got = _leaves(C.to_dict(C.preset(name)))
    assert sorted(got) == sorted(want)  # no key lost, none unaccounted for
    assert {k: v for k, v in got.items() if got[k] != want[k]} == {}
    assert C.preset(name) == presets.PRESETS[name]()


def test_keys_go_any_depth_and_runtime_parts_are_left_out_of_the_hashed_config():
    cfg = C.override(C.preset("tiny"), {"pretrain.model.depth": 12, "latent.runtime.prefetch": "0"})
    assert cfg.pretrain.model.depth == 12 and cfg.latent.runtime.prefetch == 0
    assert "latent.runtime.stream" in C.leaf_keys() and "pretrain.model.depth" in C.leaf_keys()
    h = C.hashed(cfg, ["latent", "pretrain.model.depth", "ingest"])
    assert set(h) == {"latent", "pretrain", "ingest"} and h["pretrain"] == {"model": {"depth": 12}}
    assert "runtime" not in h["latent"] and "runtime" not in h["ingest"] and h["latent"]["model"]["dim"] == 32
    streamed = C.override(cfg, {"latent.runtime.stream": True})
    assert C.hashed(streamed, ["latent", "pretrain.model.depth", "ingest"]) == h and "prefetch" not in str(h)
    assert C.hashed(cfg, ["latent"], exclude=["latent.label_batch", "latent.model.dim"])["latent"]["model"] == {
        k: v for k, v in C.to_dict(cfg.latent.model).items() if k != "dim"
    }


def test_a_shape_is_built_from_its_model_part_field_for_field():
    from vipra_jax.loaders.lam import lam_shape
    from vipra_jax.loaders.tokenizer import tokenizer_shape
    from vipra_jax.loaders.video_model import video_shape
    from vipra_jax.models.lam import LAMShape
    from vipra_jax.models.transformer import TransformerShape
    from vipra_jax.models.video_model import VideoModelShape
    from vipra_jax.models.vq_tokenizer import TokenizerShape

    names = lambda cls: {f.name for f in dataclasses.fields(cls)}  # noqa: E731
    cfg = C.preset("paper")
    assert names(LAMShape) == names(C.LatentModelConfig) | {"image_size"}
    assert lam_shape(cfg) == LAMShape(image_size=224, **dataclasses.asdict(cfg.latent.model))
    assert names(TokenizerShape) == names(C.TokenizerModelConfig) | {"image_size"}
    assert tokenizer_shape(cfg).levels == (8, 8, 8, 4, 4) and tokenizer_shape(cfg).image_size == 224
    # every video-model field lands in the transformer's or the video model's shape (bpe_vocab sizes the BPE)
    video = names(TransformerShape) | names(VideoModelShape) | {"bpe_vocab"}
    assert names(C.VideoModelConfig) <= video and names(TransformerShape) <= names(C.VideoModelConfig)
    shape = video_shape(cfg, 0, 8192, 196, 8, 16)
    assert (shape.transformer.width, shape.transformer.depth, shape.transformer.rope_theta) == (4096, 32, 5e7)
    assert (shape.text_len, shape.latent_chunk, shape.latent_codes, shape.codes_per_transition) == (128, 14, 8, 16)


@pytest.mark.parametrize(
    ("key", "value", "message"),
    [
        ("latent.run.batch_size", "-4", "latent.run.batch_size: -4; expected from 1 to 65536"),
        ("latent.run.batch_size", "1000000000000", "latent.run.batch_size: 1000000000000; expected from 1 to 65536"),
        ("latent.model.dim", "0", "latent.model.dim: 0; expected at least 1"),
        ("latent.run.steps", "-5", "latent.run.steps: -5; expected at least 1"),
        ("collect.num_envs", "0", "collect.num_envs: 0; expected from 1 to 65536"),
        ("latent.runtime.checkpoint_every", "0", "latent.runtime.checkpoint_every: 0; expected at least 1"),
        ("pretrain.run.log_every", "0", "pretrain.run.log_every: 0; expected at least 1"),
        ("latent.optim.lr", "nan", "latent.optim.lr: nan; expected a finite number"),
        ("latent.optim.lr", "inf", "latent.optim.lr: inf; expected a finite number"),
        ("latent.optim.lr", "0", "latent.optim.lr: 0.0; expected greater than 0"),
        ("finetune.model.dropout", "1", "finetune.model.dropout: 1.0; expected in [0, 1)"),
        ("latent.mix_weights", "1,-0.5", "latent.mix_weights: -0.5; expected at least 0"),
        ("latent.mix_weights", "0,0", "latent.mix_weights: [0.0, 0.0]; expected weights with a positive sum"),
        ("eval.variants", "grid,bogus", "eval.variants: 'bogus'; expected some of grid, random, held_out"),
        ("eval.tasks", "stack_cube,stack_cube", "eval.tasks: ['stack_cube', 'stack_cube'] names one twice"),
        ("collect.tasks", "", "collect.tasks: an empty list; expected some of spoon_on_towel"),
        ("tokenizer.model.levels", "8,1", "tokenizer.model.levels: [8, 1]; expected FSQ levels of at least 2"),
        ("data.jpeg_quality", "101", "data.jpeg_quality: 101; expected from 1 to 100"),
        ("latent.flow_kickin_step", "-1", "latent.flow_kickin_step: -1; expected from 0 to 2**31 - 1"),
        ("finetune.sigma_min", "-0.1", "finetune.sigma_min: -0.1; expected in [0, 1)"),
    ],
)
def test_values_out_of_range_are_refused_with_the_key_and_the_range(key, value, message):
    with pytest.raises(C.ConfigError) as e:
        C.override(C.preset("tiny"), {key: value})
    assert str(e.value).startswith(message), str(e.value)


def test_bounds_hold_for_every_preset_and_manifests_are_checked_too():
    for name in presets.PRESETS:
        C.preset(name)  # every value of every preset lies in its range (they are set through override)
    d = C.to_dict(C.preset("tiny"))
    d["latent"]["run"]["batch_size"] = 0
    with pytest.raises(C.ConfigError, match=r"^latent\.run\.batch_size: 0; expected from 1 to 65536"):
        C.from_dict(d)
    # at the range's ends: accepted
    C.override(C.preset("tiny"), {"latent.run.batch_size": "65536", "eval.max_steps": "0", "finetune.num_demos": "0"})


def test_eval_variants_are_the_env_suites_variants():
    from vipra_jax.envs.tasks import VARIANTS

    assert set(C.EVAL_VARIANTS) == set(VARIANTS)


@pytest.mark.parametrize("seed", ["-1", str(2**32), str(2**70), "x"])
def test_a_seed_out_of_range_is_one_line_before_anything_runs(tmp_path, capsys, seed):
    from stages import latent

    with pytest.raises(SystemExit) as e:
        latent.main(["--seed", seed, "--store", str(tmp_path / "store")])
    assert e.value.code == 2
    shown = repr(seed) if seed == "x" else seed  # a number is shown as parsed, a non-number quoted
    err = capsys.readouterr().err.strip().splitlines()
    assert err[-1].endswith(f"argument --seed: expected an integer from 0 to 4294967295, got {shown}")
    assert not (tmp_path / "store").exists()
