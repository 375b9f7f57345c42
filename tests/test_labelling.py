"""Labelling and tokenising across episodes in fixed batches equals the per-episode path, with one compile."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from flax import nnx

from stages import latent, tokenizer
from tests.lam_helpers import SHAPE, moving_squares
from vipra_jax.data import Episode, EpisodeMeta, write_episode
from vipra_jax.data.mcap_io import iter_episodes
from vipra_jax.models.lam import LatentActionModel
from vipra_jax.models.vq_tokenizer import TokenizerShape, VQTokenizer

LENGTHS = (5, 23, 1, 17, 40, 9)  # shorter and longer than a batch, and one step
HORIZON = 14


def _episode(i: int, n: int) -> Episode:
    frames = moving_squares(1, frames=n, size=32, seed=i)[0]
    return Episode(frames, None, None, EpisodeMeta("play", "", "widowx250s", 5.0, i, False))


@pytest.fixture(scope="module")
def episode_files(tmp_path_factory):
    root = tmp_path_factory.mktemp("episodes")
    return [write_episode(root / f"videos_{i:06d}.mcap", _episode(i, n)) for i, n in enumerate(LENGTHS)]


def label_per_episode(model, episodes, horizon, batch):
    """The labeller before cross-episode batching: host-built windows, each episode padded to whole batches."""
    infer = jax.jit(lambda m, x: m.infer_codes(x.astype(jnp.float32) / 255))
    out = []
    for ep in episodes:
        windows = latent.label_windows(ep.num_steps, horizon)
        codes = []
        for start in range(0, len(windows), batch):
            chunk = windows[start : start + batch]
            padded = np.concatenate([chunk, np.repeat(chunk[-1:], batch - len(chunk), 0)])
            ids = np.asarray(infer(model, jnp.asarray(ep.frames[padded])))[: len(chunk)]
            codes.append(ids[:, 1 : 1 + horizon])
        out.append(np.concatenate(codes).astype(np.uint8))
    return out


def tokenize_per_episode(model, frames, batch):
    """The tokeniser before cross-episode batching: each episode padded to whole batches."""
    fn = jax.jit(lambda m, x: m.tokenize(x.astype(jnp.float32) / 255))
    out = []
    for start in range(0, len(frames), batch):
        chunk = frames[start : start + batch]
        padded = np.concatenate([chunk, np.repeat(chunk[-1:], batch - len(chunk), 0)])
        out.append(np.asarray(fn(model, jnp.asarray(padded)))[: len(chunk)])
    return np.concatenate(out).reshape(len(frames), -1).astype(np.int32)


def test_iter_episodes_reads_in_order_on_threads(episode_files):
    eps = list(iter_episodes(episode_files, workers=3, ahead=2))
    assert [e.num_steps for e in eps] == list(LENGTHS) and [e.meta.seed for e in eps] == list(range(len(LENGTHS)))
    np.testing.assert_array_equal(eps[3].frames, _episode(3, 17).frames)


@pytest.mark.parametrize("batch", [8, 16])
def test_labels_across_episodes_equal_the_per_episode_labeller(episode_files, batch):
    model = LatentActionModel(SHAPE, rngs=nnx.Rngs(3))
    want = label_per_episode(model, list(iter_episodes(episode_files)), HORIZON, batch)
    got = latent.label_episodes(model, iter_episodes(episode_files), HORIZON, batch)
    assert [g.shape for g in got] == [(n, HORIZON, SHAPE.codes_per_transition) for n in LENGTHS]
    assert all(g.dtype == np.uint8 for g in got)
    assert len(np.unique(np.concatenate(want))) > 1  # codes that can disagree
    for g, w in zip(got, want, strict=True):
        np.testing.assert_array_equal(g, w)
    # one compiled shape serves every episode length: other lengths compile nothing new
    compiled = latent._infer_windows(nnx.split(model)[0])._cache_size()
    again = latent.label_episodes(model, iter_episodes(episode_files[::-1][:3]), HORIZON, batch)
    assert latent._infer_windows(nnx.split(model)[0])._cache_size() == compiled
    np.testing.assert_array_equal(again[0], got[-1])


def test_labelling_no_episodes_gives_no_labels():
    assert latent.label_episodes(LatentActionModel(SHAPE, rngs=nnx.Rngs(0)), iter([]), HORIZON, 8) == []


def test_tokens_across_episodes_equal_the_per_episode_tokeniser(episode_files):
    model = VQTokenizer(
        TokenizerShape(image_size=32, channels=8, downsample=4, levels=(4, 4, 4), res_blocks=1), rngs=nnx.Rngs(1)
    )
    eps = list(iter_episodes(episode_files))
    got = tokenizer.tokenize_episodes(model, (e.frames for e in eps), batch=16)
    assert [g.shape for g in got] == [(n, 64) for n in LENGTHS] and all(g.dtype == np.int32 for g in got)
    assert len(np.unique(np.concatenate(got))) > 1
    for g, ep in zip(got, eps, strict=True):
        np.testing.assert_array_equal(g, tokenize_per_episode(model, ep.frames, 16))
    np.testing.assert_array_equal(tokenizer.tokenize_frames(model, eps[4].frames, 16), got[4])
    assert tokenizer._tokenize_batch(nnx.split(model)[0])._cache_size() == 1  # one compile for all those calls
