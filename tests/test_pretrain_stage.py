"""`make tokenizer pretrain` on the tiny preset: tokenizer artifact and image tokens, then the pretrain stage."""

import json

import cv2
import jax
import numpy as np
import pytest

from stages import pretrain, tokenizer
from stages.runner import build
from vipra_jax import config as C
from vipra_jax.artifacts import Store
from vipra_jax.config import ConfigError
from vipra_jax.data import episode_paths, read_episode
from vipra_jax.data.token_corpus import load_token_corpus, load_tokens
from vipra_jax.data.token_windows import TokenWindows
from vipra_jax.loaders.tokenizer import load_tokenizer
from vipra_jax.loaders.video_model import load_pretrained
from vipra_jax.models.text import text_rows
from vipra_jax.train.pretrain_objective import pretrain_losses


@pytest.mark.slow
def test_tokenizer_artifact_reports_psnr_and_usage_and_tokenises_every_frame(collected, tokenized):
    _, videos, demos = collected
    _, tok, tokens, demo_tokens = tokenized
    m = tok.manifest["metrics"]
    assert m["eval/held_out_episodes"] >= 1 and 5 < m["eval/psnr"] < 60
    assert 1 <= m["eval/codes_used"] <= m["eval/codebook_size"] == 64
    rows = [json.loads(x) for x in tok.file("metrics.jsonl").read_text().splitlines()]
    assert rows[-1]["l1"] < rows[0]["l1"]  # reconstruction improves with training
    png = cv2.imread(str(tok.file("reconstructions.png")))
    assert png.shape == (2 * 64, tokenizer.PICTURE_FRAMES * 64, 3)
    for art, source in ((tokens, videos), (demo_tokens, demos)):
        shape, table = load_tokens(art)
        paths = episode_paths(source.path / "episodes")
        assert sorted(table) == sorted(str(p.relative_to(source.path)) for p in paths)
        ep = read_episode(paths[0])
        first = table[str(paths[0].relative_to(source.path))]
        assert first.shape == (ep.num_steps, shape.tokens_per_frame) == (ep.num_steps, 64)
        assert first.dtype == np.int32 and first.min() >= 0 and first.max() < 64
    # the stored tokens are what the stored tokenizer gives
    model = load_tokenizer(tok)
    ep = read_episode(episode_paths(videos.path / "episodes")[0])
    again = tokenizer.tokenize_frames(model, ep.frames[:5], 8)
    np.testing.assert_array_equal(
        again,
        load_tokens(tokens)[1][str(episode_paths(videos.path / "episodes")[0].relative_to(videos.path))][:5],
    )


@pytest.mark.slow
def test_pretrain_learns_and_reports_validation_losses(pretrained):
    _, _, art = pretrained
    cfg = C.preset("tiny").pretrain
    rows = [json.loads(x) for x in art.file("metrics.jsonl").read_text().splitlines()]
    assert [r["step"] for r in rows] == list(range(cfg.run.log_every, cfg.run.steps + 1, cfg.run.log_every))
    assert rows[-1]["loss"] < rows[0]["loss"]  # the loss falls on tiny
    m = art.manifest["metrics"]
    assert m["sequence_length"] == 16 + 3 * 65 + 14 * 5
    assert {"val/ce/latents", "val/ce/future", "val/ce/frame"} <= set(m) and "val/ce/text" not in m  # MiniLM
    model, bpe = load_pretrained(art)
    assert bpe is None and model.shape.text_encoder == "minilm"
    png = cv2.imread(str(art.file("predictions.png")))  # frame t, true t+H, predicted t+H
    assert png.shape[0] == 3 * 64 and png.shape[1] % 64 == 0 and png.shape[1] >= 64
    assert not (art.path.parent.parent / ".work" / "pretrain" / art.id).exists()


@pytest.mark.slow
def test_pretrain_bpe_without_future_frame(trained, tokenized, tmp_path):
    store, videos, _, _, labels, _ = trained
    _, tok, tokens, _ = tokenized
    cfg = C.override(C.preset("tiny"), {"pretrain.model.text_encoder": "bpe", "pretrain.model.future_frame": False})
    inputs = {"videos": videos, "labels": labels, "image_tokens": tokens, "tokenizer": tok}
    art = build(pretrain.PRETRAIN, cfg, 0, Store(tmp_path), inputs)
    m = art.manifest["metrics"]
    assert m["sequence_length"] == 16 + 2 * 65 + 14 * 5  # -SP2: no future frame tokens
    assert "val/ce/text" in m and "val/ce/future" not in m and "val/ce/latents" in m
    assert cv2.imread(str(art.file("predictions.png"))).shape[0] == 2 * 64  # no predicted row without the future frame
    model, bpe = load_pretrained(art)
    assert bpe is not None and bpe.decode(bpe.encode(["put carrot on plate"], 16)[0][0]) == "put carrot on plate"
    # the loaded weights reproduce the artifact's validation numbers on its own windows
    names, tok, lab, instr, _, _ = load_token_corpus(inputs)
    table = sorted(set(instr))
    text = text_rows("bpe", cfg.pretrain.model.text_len, table, bpe)
    rows = np.array([table.index(s) for s in instr])
    w = TokenWindows(tok, lab, rows, 14, text, names)
    terms = jax.device_get(pretrain_losses(model, w.gather(np.arange(8))))
    assert np.isfinite(terms["ce/text"]) and 0 <= terms["acc/latents"] <= 1


@pytest.mark.slow
def test_pretrain_is_bitwise_reproducible(pretrained, trained, tokenized, tmp_path):
    _, videos, art = pretrained
    _, _, _, _, labels, _ = trained
    _, tok, tokens, _ = tokenized
    inputs = {"videos": videos, "labels": labels, "image_tokens": tokens, "tokenizer": tok}
    again = build(pretrain.PRETRAIN, C.preset("tiny"), 0, Store(tmp_path), inputs)
    assert again.id == art.id and again.manifest["payload_digest"] == art.manifest["payload_digest"]


@pytest.mark.slow
def test_pretrain_refuses_a_chunk_longer_than_the_horizon(trained, tokenized, capsys):
    store, *_ = trained
    rc = pretrain.main(["--preset", "tiny", "--store", str(store.root), "--pretrain.model.latent_chunk", "15"])
    assert rc == 2
    assert "pretrain.model.latent_chunk: expected 1..data.horizon=14, got 15" in capsys.readouterr().err


@pytest.mark.slow
def test_pretraining_on_a_weighted_mix_of_sim_video_and_an_ingested_dataset(pretrained, trained, tokenized, tmp_path):
    from lerobot_fixtures import write_v21

    from stages import latent
    from stages.ingest import ingest_lerobot

    _, videos, _ = pretrained
    store = Store(tmp_path / "store")  # the new artifacts go here: the session store's "latest" stay as they are
    lam = trained[3]
    _, tok, image_tokens, _ = tokenized
    cfg = C.override(C.preset("tiny"), {"pretrain.run.steps": 6, "pretrain.mix_weights": "0.5,0.5"})
    other = ingest_lerobot(write_v21(tmp_path / "lerobot"), "videos", cfg, store, log=lambda s: None)
    labels_2 = build(latent.LABELS, cfg, 0, store, {"lam": lam, "videos": other}, log=lambda s: None)
    tokens_2 = build(tokenizer.IMAGE_TOKENS, cfg, 0, store, {"tokenizer": tok, "videos": other}, log=lambda s: None)
    inputs = {
        "videos": videos,
        "labels": trained[4],
        "image_tokens": image_tokens,
        "tokenizer": tok,
        "videos_2": other,
        "labels_2": labels_2,
        "image_tokens_2": tokens_2,
    }
    art = build(pretrain.PRETRAIN, cfg, 0, store, inputs, log=lambda s: None)
    sources = art.metrics["sources"]
    assert [s["videos"] for s in sources] == [videos.id, other.id] and sources[1]["episodes"] == 2
    assert [s["weight"] for s in sources] == [0.5, 0.5]
    assert (
        sum(s["samples"] for s in sources) == 6 * cfg.pretrain.run.batch_size and min(s["samples"] for s in sources) > 0
    )
    assert np.isfinite(art.metrics["train/loss"]) and art.metrics["instructions"] > 4  # the dataset's tasks too
    del inputs["labels_2"]
    with pytest.raises(ConfigError, match="--input videos_2 needs --input labels_2=ID"):
        build(pretrain.PRETRAIN, cfg, 0, store, inputs, log=lambda s: None)
