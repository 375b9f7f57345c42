import dataclasses
import json

import pytest

from vipra_jax import config as C


def test_presets_build_and_differ():
    tiny, small, paper = (C.preset(n) for n in ("tiny", "small", "paper"))
    assert (tiny.preset, small.preset, paper.preset) == ("tiny", "small", "paper")
    assert tiny.latent.dim < small.latent.dim < paper.latent.dim
    assert tiny.pretrain.width < small.pretrain.width < paper.pretrain.width
    # demos: training + validation-only, and exactly the training ones are finetuned on
    for cfg, split in ((tiny, (4, 2)), (small, (100, 20)), (paper, (100, 20))):
        assert (cfg.collect.demo_episodes, cfg.collect.val_demo_episodes) == split
        assert cfg.finetune.num_demos == split[0] and cfg.finetune.action_chunk == cfg.data.horizon == 14
    # the official finetune loader augments (img_aug); tiny stays fast without it
    assert (tiny.finetune.augment, small.finetune.augment, paper.finetune.augment) == (False, True, True)


def test_paper_preset_carries_published_hyperparameters():
    lat = C.preset("paper").latent
    # laq/configs/config.py of the official code (docs/sources.md §1)
    assert (lat.dim, lat.patch_size, lat.enc_depth, lat.dec_depth, lat.heads, lat.dim_head) == (768, 14, 6, 8, 16, 64)
    assert (lat.codebook_size, lat.quant_dim, lat.code_grid**2) == (8, 32, 16)
    assert (lat.lr, lat.batch_size, lat.steps, lat.max_grad_norm) == (1e-4, 18, 300_000, 6.0)
    assert (lat.flow_kickin_step, lat.flow_warmup_steps, lat.flow_weight, lat.lpips_weight) == (
        60_000,
        10_000,
        0.1,
        0.5,
    )
    pre = C.preset("paper").pretrain
    assert (pre.lr, pre.batch_size, pre.latent_action_weight, pre.latent_state_weight, pre.text_weight) == (
        4e-5,
        320,
        0.48,
        0.48,
        0.02,
    )
    ft = C.preset("paper").finetune
    assert (ft.lr, ft.batch_size, ft.flow_steps, ft.time_beta_a, ft.time_beta_b) == (4e-4, 512, 10, 1.5, 1.0)
    assert (ft.steps, ft.num_demos, C.preset("paper").collect.demo_episodes) == (12_000, 100, 100)  # SIMPLER
    assert C.preset("paper").data.horizon == 14


def test_configs_are_frozen():
    cfg = C.preset("tiny")
    with pytest.raises(dataclasses.FrozenInstanceError):
        cfg.latent.lr = 1.0


def test_cli_overrides_preset_then_keys():
    cfg, rest = C.parse_args(
        [
            "--preset",
            "small",
            "--latent.lr",
            "3e-4",
            "--finetune.future_frame_loss=false",
            "--collect.tasks",
            "stack_cube,carrot_on_plate",
            "--seed",
            "3",
        ]
    )
    assert cfg.preset == "small"
    assert cfg.latent.lr == 3e-4
    assert cfg.latent.dim == C.preset("small").latent.dim  # untouched keys keep the preset's values
    assert cfg.finetune.future_frame_loss is False
    assert cfg.collect.tasks == ("stack_cube", "carrot_on_plate")
    assert rest == ["--seed", "3"]


def test_preset_applies_before_overrides_wherever_it_appears():
    cfg, _ = C.parse_args(["--latent.steps", "7", "--preset", "small"])
    assert cfg.preset == "small" and cfg.latent.steps == 7


def test_int_accepts_underscores_and_float_accepts_ints():
    cfg = C.override(C.preset("tiny"), {"latent.steps": "120_000", "latent.lr": 1})
    assert cfg.latent.steps == 120_000 and cfg.latent.lr == 1.0 and isinstance(cfg.latent.lr, float)


@pytest.mark.parametrize(
    "key,value,fragment",
    [
        ("latnt.lr", "1", "latnt.lr: unknown key (did you mean 'latent'?)"),
        ("latent.lrr", "1", "latent.lrr: unknown key (did you mean 'lr'?)"),
        ("latent", "1", "latent: expected a dotted key"),
        ("latent.lr", "fast", "latent.lr: expected float, got 'fast'"),
        ("latent.steps", "3.5", "latent.steps: expected int, got '3.5'"),
        ("latent.steps", True, "latent.steps: expected int, got True"),
        ("finetune.future_frame_loss", "maybe", "finetune.future_frame_loss: expected bool"),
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
    with pytest.raises(C.ConfigError, match="latent.lr: missing value"):
        C.parse_args(["--latent.lr"])


def test_dict_round_trip_through_json():
    cfg, _ = C.parse_args(["--preset", "small", "--pretrain.depth", "3", "--eval.tasks", "stack_cube"])
    back = C.from_dict(json.loads(json.dumps(C.to_dict(cfg))))
    assert back == cfg


def test_from_dict_refuses_unknown_sections_and_fields():
    d = C.to_dict(C.preset("tiny"))
    d["pretrain"]["widht"] = 3
    with pytest.raises(C.ConfigError, match=r"pretrain\.widht: unknown key \(did you mean 'width'\?\)"):
        C.from_dict(d)
    with pytest.raises(C.ConfigError, match="trainer: unknown key"):
        C.from_dict({"preset": "tiny", "trainer": {}})


def test_cpu_preset_runs_native_physics_and_evaluates_96_episodes_per_task_and_variant():
    cfg = C.preset("cpu")
    assert cfg.physics.backend == "native" and C.preset("small").physics.backend == "mjx"
    assert cfg.eval.episodes * cfg.eval.seeds == 96 and set(cfg.eval.variants) == {"grid", "held_out"}
    c = cfg.collect
    actionless = len(C.SIMPLER_TASKS) * (c.video_episodes_per_task + c.hand_episodes_per_task) + c.play_episodes
    assert actionless >= 300 and c.demo_episodes == cfg.finetune.num_demos == 100
    assert cfg.latent.max_codebook_update_step < cfg.latent.steps
