"""Weighted corpora: the latent stage trains on a mixture of `videos` artifacts (robot sim + ingested clips)."""

import json

import numpy as np
import pytest
from episodes import make_episode
from lerobot_fixtures import write_ssv2, write_v21

from stages import latent
from stages.ingest import ingest_lerobot, ingest_videos
from stages.runner import build
from vipra_jax import config as C
from vipra_jax.artifacts import Store
from vipra_jax.config import ConfigError
from vipra_jax.data import read_episode
from vipra_jax.data.clips import ClipDataset, MixtureClips
from vipra_jax.data.episode import EpisodeError


def _clips(n_eps, size=16, seed=0):
    return ClipDataset([make_episode(num_steps=8, size=size, seed=seed + i, actions=False) for i in range(n_eps)], 4)


def test_streaming_clips_read_the_same_batches_from_the_files(tmp_path):
    from vipra_jax.data import write_episodes
    from vipra_jax.data.clips import StreamingClips
    from vipra_jax.data.mcap_io import read_frames

    eps = [make_episode(num_steps=n, size=16, seed=i, actions=False) for i, n in enumerate((9, 3, 12))]
    paths = write_episodes(tmp_path, eps)
    mem = ClipDataset([read_episode(p) for p in paths], 4, stride=2)  # the JPEG round trip on both sides
    disk = StreamingClips(paths, 4, stride=2)
    assert len(disk) == len(mem) and disk.skipped == mem.skipped == 1 and disk.image_hw == (16, 16)
    for step in range(3):
        np.testing.assert_array_equal(disk.batch(step, 5, seed=2), mem.batch(step, 5, seed=2))
    np.testing.assert_array_equal(read_frames(paths[2], [5, 0, 5]), read_episode(paths[2]).frames[[5, 0, 5]])
    with pytest.raises(EpisodeError, match="frames 0..12 asked for, the episode has 12 steps"):
        read_frames(paths[2], [0, 12])


def test_prefetcher_returns_the_step_batches_and_works_ahead():
    from vipra_jax.data.clips import Prefetcher

    calls = []

    def fn(step):
        calls.append(step)
        return step * 10

    pre = Prefetcher(fn, depth=2)
    assert [pre(k) for k in range(4)] == [0, 10, 20, 30]
    assert pre(7) == 70 and pre(2) == 20  # out of order: computed on demand
    import time

    time.sleep(0.2)
    assert {1, 2, 3, 4}.issubset(calls) and calls.count(1) == 1  # steps ahead were prepared, once


def test_mixture_draws_sources_by_weight_deterministically():
    a, b = _clips(4), _clips(1, seed=9)  # 20 clips vs 5
    mix = MixtureClips([a, b], [0.2, 0.8])
    counts = mix.counts(200, 16, seed=3)
    assert counts.sum() == 3200 and abs(counts[1] / 3200 - 0.8) < 0.03  # the weight, not the 20:5 clip ratio
    np.testing.assert_array_equal(mix.batch(7, 16, 3), mix.batch(7, 16, 3))
    assert not np.array_equal(mix.batch(7, 16, 3), mix.batch(8, 16, 3))
    src, clip = mix.draws(7, 16, 3)
    assert all(c < len([a, b][s]) for s, c in zip(src, clip, strict=True))
    with pytest.raises(EpisodeError, match="different frame sizes"):
        MixtureClips([a, _clips(1, size=8)], [1, 1])
    with pytest.raises(ValueError, match="weights must be >= 0"):
        MixtureClips([a, b], [0, 0])


@pytest.mark.slow
def test_a_mixed_corpus_trains_the_tiny_latent_stage(tmp_path):
    store = Store(tmp_path / "store")
    cfg = C.override(
        C.preset("tiny"),
        {  # tiny's own steps and batch: the train step is the tiny chain's program (the compile cache has it)
            "latent.mix_weights": "0.75,0.25",
            "latent.runtime.stream": True,
        },
    )
    robot = ingest_lerobot(write_v21(tmp_path / "lerobot"), "videos", cfg, store, log=lambda s: None)
    clips_dir, labels = write_ssv2(tmp_path / "ssv2")
    human = ingest_videos(clips_dir, labels, cfg, store, log=lambda s: None)
    art = build(latent.LATENT, cfg, 0, store, {"videos": robot, "videos_2": human}, log=lambda s: None)
    assert art.inputs == {"videos": robot.id, "videos_2": human.id}
    sources = art.metrics["sources"]
    assert [s["artifact"] for s in sources] == [robot.id, human.id]
    assert [s["weight"] for s in sources] == [0.75, 0.25] and [s["episodes"] for s in sources] == [2, 2]
    assert sum(s["samples"] for s in sources) == 30 * 8 and sources[0]["samples"] > sources[1]["samples"]
    rows = [json.loads(x) for x in art.file("metrics.jsonl").read_text().splitlines()]
    assert rows and all(np.isfinite(r["loss"]) for r in rows)
    with pytest.raises(ConfigError, match="latent.mix_weights: 3 weights for the inputs \\['videos', 'videos_2'\\]"):
        build(
            latent.LATENT,
            C.override(cfg, {"latent.mix_weights": "1,1,1"}),
            0,
            store,
            {"videos": robot, "videos_2": human},
            log=lambda s: None,
        )


def test_mixture_windows_put_each_source_sample_in_its_slot():
    from vipra_jax.data.token_windows import MixtureWindows, TokenWindows
    from vipra_jax.models.batch import Text

    text = Text(np.ones((1, 4), bool), ids=np.zeros((1, 4), np.int32))

    def source(value, n_eps):
        tokens = [np.full((10, 3), value, np.int32) for _ in range(n_eps)]
        labels = [np.full((10, 2, 1), value, np.int32) for _ in range(n_eps)]
        return TokenWindows(tokens, labels, [0] * n_eps, 2, text)

    mix = MixtureWindows([source(5, 3), source(7, 1)], [1.0, 3.0])
    src, _ = mix.draws(4, 32, seed=1)
    b = mix.batch(4, 32, seed=1)
    np.testing.assert_array_equal(b.obs.frames[:, 0, 0], np.where(src == 0, 5, 7))  # each sample from its source
    np.testing.assert_array_equal(b.latents[:, 0, 0], np.where(src == 0, 5, 7))
    assert b.obs.text.ids.shape == (32, 4) and b.obs.text.features is None and b.actions is None
    assert abs(mix.counts(50, 32, 1)[1] / 1600 - 0.75) < 0.04


def test_token_windows_give_k_action_chunks_and_the_pixels_of_their_frames():
    from vipra_jax.data.token_windows import TokenWindows
    from vipra_jax.models.batch import Text

    text = Text(np.ones((1, 4), bool), ids=np.zeros((1, 4), np.int32))
    tokens = [np.arange(6)[:, None].repeat(3, 1).astype(np.int32)]  # frame t's tokens are all t
    actions = [np.arange(6, dtype=np.float32)[:, None].repeat(7, 1)]
    images = [np.arange(6, dtype=np.uint8)[:, None, None, None].repeat(4, 1).repeat(4, 2).repeat(3, 3)]
    w = TokenWindows(tokens, None, [0], 3, text, ["ep"], actions=actions, action_chunk=1, images=images)
    b = w.gather(np.array([0, 4]))
    o = b.obs
    assert b.actions.shape == (2, 1, 7) and b.actions[:, 0, 0].tolist() == [0.0, 4.0]  # a chunk of 1
    assert o.images.shape == (2, 2, 4, 4, 3) and o.future_images.shape == (2, 4, 4, 3) and b.latents is None
    # pixels and tokens of the same frames: t-1 (clamped at 0), t and t+H (clamped at the end)
    np.testing.assert_array_equal(o.images[:, :, 0, 0, 0], o.frames[:, :, 0])
    np.testing.assert_array_equal(o.future_images[:, 0, 0, 0], o.future[:, 0])
    assert o.future[:, 0].tolist() == [3, 5] and w.names == ["ep"]
    full = TokenWindows(tokens, None, [0], 3, text, actions=actions).gather(np.array([4]))
    assert full.actions.shape == (1, 3, 7) and full.obs.images is None


@pytest.mark.slow
def test_streamed_tokenizer_training_gives_the_in_memory_artifact(tmp_path):
    from stages import tokenizer

    store = Store(tmp_path / "store")
    cfg = C.override(C.preset("tiny"), {"tokenizer.run.steps": 3, "tokenizer.holdout_every": 2})
    videos = ingest_lerobot(write_v21(tmp_path / "lerobot"), "videos", cfg, store, log=lambda s: None)
    mem = build(tokenizer.TOKENIZER, cfg, 0, store, {"videos": videos}, log=lambda s: None)
    disk = build(
        tokenizer.TOKENIZER,
        C.override(cfg, {"tokenizer.runtime.stream": True, "tokenizer.runtime.prefetch": 0}),
        0,
        store,
        {"videos": videos},
        force=True,  # built again, streamed this time
        log=lambda s: None,
    )
    # streaming is runtime: the same id, because it is the same payload, bit for bit
    assert disk.id == mem.id and disk.manifest["payload_digest"] == mem.manifest["payload_digest"]
