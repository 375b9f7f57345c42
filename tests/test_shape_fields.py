"""Each architecture field is declared once (`vipra_jax.architecture`): the models' shapes are their config parts
plus what comes from another section, the shape files artifacts hold (old ones included) load into them and are
written back byte for byte, and a field's bound is on its annotation, for a preset and a shape file alike."""

import dataclasses
import json

import pytest

from vipra_jax import architecture, fields
from vipra_jax import config as C
from vipra_jax.config_cli import key_help, override
from vipra_jax.loaders.lam import lam_shape
from vipra_jax.loaders.policy import action_shape, visuomotor_shape
from vipra_jax.loaders.tokenizer import tokenizer_shape
from vipra_jax.loaders.video_model import video_shape, video_shape_from_json, video_shape_to_json
from vipra_jax.models.lam import LAMShape
from vipra_jax.models.transformer import TransformerShape
from vipra_jax.models.video_action_head import ActionShape
from vipra_jax.models.visuomotor_head import VisuomotorShape
from vipra_jax.models.vq_tokenizer import TokenizerShape

# shape files as the code before `vipra_jax.architecture` wrote them (the tiny preset's, 2026-12)
OLD_LAM_JSON = """{
 "attention": "xla",
 "code_grid": 2,
 "codebook_size": 8,
 "dec_depth": 1,
 "decoder_context": "previous",
 "dim": 32,
 "dim_head": 16,
 "enc_depth": 1,
 "heads": 2,
 "image_size": 64,
 "patch_size": 8,
 "peg": true,
 "quant_dim": 32,
 "quantize_delta": true,
 "residual_decoder": true,
 "time_padding": "none",
 "vit_depth": 1,
 "vit_heads": 2,
 "vit_registers": 0
}"""
OLD_ACTION_JSON = """{
 "action_attention": "causal",
 "action_dim": 7,
 "bins": 256,
 "dropout": 0.1,
 "future_frame_loss": false,
 "horizon": 14,
 "kind": "fm"
}"""
OLD_TOKENIZER_JSON = """{
 "channels": 32,
 "downsample": 8,
 "image_size": 64,
 "levels": [
  4,
  4,
  4
 ],
 "patch": 1,
 "res_blocks": 1
}"""
# model.json of a video model as the code before TransformerModelConfig wrote it (tiny; vocabularies made up)
OLD_VIDEO_MODEL_JSON = """{
 "codes_per_transition": 4,
 "future_frame": true,
 "image_codes": 66,
 "image_tokens": 64,
 "latent_actions": true,
 "latent_chunk": 14,
 "latent_codes": 8,
 "text_encoder": "minilm",
 "text_len": 16,
 "text_vocab": 50,
 "transformer": {
  "attention": "xla",
  "depth": 2,
  "dtype": "float32",
  "head_dim": 0,
  "heads": 4,
  "kv_heads": 4,
  "mlp_dim": 128,
  "norm_eps": 1e-05,
  "remat": "none",
  "rope_theta": 10000.0,
  "scan_layers": true,
  "width": 64
 }
}"""
# visuomotor.json as the code before VisuomotorModelConfig wrote it (tiny, BPE instruction, proprio read)
OLD_VISUOMOTOR_JSON = """{
 "action_dim": 7,
 "blocks": 1,
 "denoiser_blocks": 2,
 "denoiser_kernel": 5,
 "denoiser_width": 64,
 "feature_dim": 64,
 "groups": 4,
 "horizon": 14,
 "image_size": 32,
 "keypoints": 16,
 "proprio_dim": 8,
 "stem_stride": 1,
 "text_encoder": "bpe",
 "text_len": 16,
 "text_vocab": 50,
 "widths": [
  8,
  16
 ]
}"""


@pytest.mark.parametrize(
    ("shape", "part", "extra"),
    [
        (LAMShape, architecture.LatentModelConfig, {"image_size"}),
        (TokenizerShape, architecture.TokenizerModelConfig, {"image_size"}),
        (ActionShape, architecture.ActionModelConfig, {"action_dim"}),
        (TransformerShape, architecture.TransformerModelConfig, set()),
        (
            VisuomotorShape,
            architecture.VisuomotorModelConfig,
            {"image_size", "horizon", "action_dim", "text_vocab", "proprio_dim"},
        ),
    ],
)
def test_a_shape_is_its_config_part_plus_what_another_section_gives(shape, part, extra):
    assert issubclass(shape, part)
    assert shape.__annotations__.keys() == extra  # the shape declares nothing of the part again
    names = {f.name for f in dataclasses.fields(shape)}
    assert names == {f.name for f in dataclasses.fields(part)} | extra
    # the config's parts are these classes: one declaration for the config key and the shape
    assert C.field_types(C.LatentConfig)["model"] is architecture.LatentModelConfig
    assert C.field_types(C.FinetuneConfig)["model"] is architecture.ActionModelConfig
    # pretrain.model and finetune.visuomotor keep their flat keys: each config is the part plus its other fields
    assert C.field_types(C.PretrainConfig)["model"] is C.VideoModelConfig
    assert issubclass(C.VideoModelConfig, architecture.TransformerModelConfig)
    assert C.field_types(C.FinetuneConfig)["visuomotor"] is C.VisuomotorConfig
    assert issubclass(C.VisuomotorConfig, architecture.VisuomotorModelConfig)


def test_old_shape_files_load_and_are_written_back_byte_for_byte():
    lam = LAMShape(**json.loads(OLD_LAM_JSON))
    assert (lam.dim, lam.time_padding, lam.quantize_delta, lam.grid) == (32, "none", True, 8)
    assert json.dumps(lam.__dict__, indent=1, sort_keys=True) == OLD_LAM_JSON  # as stages/latent.py writes it
    action = ActionShape.from_json(OLD_ACTION_JSON)
    assert (action.head, action.action_chunk, action.kind, action.horizon) == ("fm", 14, "fm", 14)
    assert action.to_json().decode() == OLD_ACTION_JSON
    tok = TokenizerShape.from_json(OLD_TOKENIZER_JSON)
    assert (tok.levels, tok.grid, tok.codebook_size) == ((4, 4, 4), 8, 64)
    assert tok.to_json().decode() == OLD_TOKENIZER_JSON
    video = video_shape_from_json(OLD_VIDEO_MODEL_JSON)
    assert (video.transformer.width, video.transformer.norm_eps, video.text_vocab, video.seq_len) == (64, 1e-5, 50, 281)
    assert video_shape_to_json(video).decode() == OLD_VIDEO_MODEL_JSON
    vm = VisuomotorShape.from_json(OLD_VISUOMOTOR_JSON)
    assert (vm.widths, vm.text_encoder, vm.text_vocab, vm.proprio_dim, vm.image_size) == ((8, 16), "bpe", 50, 8, 32)
    assert vm.to_json().decode() == OLD_VISUOMOTOR_JSON


def test_the_config_builds_the_shapes_the_old_files_hold():
    cfg = override(
        C.preset("tiny"),
        {
            "latent.model.decoder_context": "previous",
            "latent.model.time_padding": "none",
            "latent.model.quantize_delta": "true",
            "latent.model.residual_decoder": "true",
            "finetune.model.action_chunk": "14",
        },
    )
    assert lam_shape(cfg) == LAMShape(**json.loads(OLD_LAM_JSON))
    assert action_shape(cfg).to_json().decode() == OLD_ACTION_JSON
    assert tokenizer_shape(override(cfg, {"tokenizer.model.levels": "4,4,4"})).to_json().decode() == OLD_TOKENIZER_JSON
    assert video_shape_to_json(video_shape(cfg, 50, 66, 64, 8, 4)).decode() == OLD_VIDEO_MODEL_JSON
    baseline = override(cfg, {"finetune.visuomotor.text_encoder": "bpe", "finetune.visuomotor.proprio": "true"})
    assert visuomotor_shape(baseline, 32, 50).to_json().decode() == OLD_VISUOMOTOR_JSON


def test_a_bound_on_a_field_holds_for_an_override_and_a_shape_file_alike():
    with pytest.raises(C.ConfigError, match=r"^latent\.model\.dim: 0; expected at least 1$"):
        override(C.preset("tiny"), {"latent.model.dim": "0"})
    with pytest.raises(C.ConfigError, match=r"^latent\.model\.dim: 0; expected at least 1$"):
        LAMShape(**{**json.loads(OLD_LAM_JSON), "dim": 0})
    with pytest.raises(C.ConfigError, match=r"^finetune\.model\.dropout: 1\.0; expected in \[0, 1\)$"):
        ActionShape.from_json(json.dumps({**json.loads(OLD_ACTION_JSON), "dropout": 1.0}))
    with pytest.raises(C.ConfigError, match=r"^finetune\.model\.head: expected one of 'fm', 'ar', got 'dit'$"):
        ActionShape.from_json(json.dumps({**json.loads(OLD_ACTION_JSON), "kind": "dit"}))
    with pytest.raises(C.ConfigError, match=r"^tokenizer\.model\.levels: \[4, 1\]; expected FSQ levels of at least 2"):
        TokenizerShape(levels=(4, 1))
    with pytest.raises(C.ConfigError, match=r"^pretrain\.model\.rope_theta: 0\.0; expected greater than 0$"):
        video_shape_from_json(OLD_VIDEO_MODEL_JSON.replace('"rope_theta": 10000.0', '"rope_theta": 0.0'))
    with pytest.raises(C.ConfigError, match=r"^finetune\.visuomotor\.blocks: 0; expected at least 1$"):
        VisuomotorShape.from_json(json.dumps({**json.loads(OLD_VISUOMOTOR_JSON), "blocks": 0}))
    with pytest.raises(C.ConfigError, match=r"^finetune\.visuomotor\.blocks: 0; expected at least 1$"):
        override(C.preset("tiny"), {"finetune.visuomotor.blocks": "0"})
    # the bound is the annotation's: one place to read it
    _, meta = fields.split(C.field_types(architecture.LatentModelConfig)["dim"])
    assert meta == (fields.Bounds(1, fields.INT_MAX, "at least 1"),)


def test_key_help_lists_every_key_of_the_sections_with_type_default_and_comment():
    small = C.preset("small")
    text = key_help(small, ["latent", "data"])
    lines = text.splitlines()
    assert len(lines) == sum(k.partition(".")[0] in ("latent", "data") for k in C.leaf_keys())
    assert f"  --latent.model.dim int (default {small.latent.model.dim})" in lines  # the preset's value, no comment
    assert any(
        line.startswith("  --latent.model.code_grid int (default ") and "codes per transition" in line for line in lines
    )
    assert "  --data.frame_format one of 'png', 'jpeg' (default 'png'): How episodes store frames" in text
    # a runtime key (declared in a base class) and an empty tuple, as the command line would give them
    assert f"  --latent.runtime.checkpoint_every int (default {small.latent.runtime.checkpoint_every})" in lines
    assert any(
        line.startswith("  --latent.mix_weights tuple of float (default ''): Sampling weights") for line in lines
    )
    assert "--pretrain." not in text
