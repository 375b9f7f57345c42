import jax
import numpy as np
import pytest
from episodes import make_episode

from vipra_jax.data import EpisodeError, WindowedDataset, pad_action_chunk, to_device

H = 14


@pytest.fixture(scope="module")
def episodes():
    return [make_episode(num_steps=n, size=16, seed=i) for i, n in enumerate((20, 9, 31))]


def test_every_step_of_every_episode_is_one_window(episodes):
    ds = WindowedDataset(episodes, horizon=H)
    assert len(ds) == 20 + 9 + 31
    assert [tuple(x) for x in ds.index[18:23]] == [(0, 18), (0, 19), (1, 0), (1, 1), (1, 2)]


def test_window_inside_the_episode(episodes):
    ds = WindowedDataset(episodes, horizon=H)
    w = ds[3]  # episode 0, t = 3
    ep = episodes[0]
    np.testing.assert_array_equal(w.frames, ep.frames[[2, 3]])
    np.testing.assert_array_equal(w.future_frame, ep.frames[3 + H])
    np.testing.assert_array_equal(w.actions, ep.actions[3 : 3 + H])
    assert w.action_mask.all() and w.instruction == ep.meta.instruction and (w.episode, w.step) == (0, 3)


def test_padding_past_the_end_is_zero_deltas_plus_last_gripper(episodes):
    ds = WindowedDataset(episodes, horizon=H)
    ep = episodes[0]  # 20 steps, gripper -1 in the second half
    w = ds[15]  # t = 15: actions 15..19 real, 9 padded
    np.testing.assert_array_equal(w.actions[:5], ep.actions[15:20])
    np.testing.assert_array_equal(w.actions[5:, :6], np.zeros((9, 6), np.float32))
    np.testing.assert_array_equal(w.actions[5:, 6], np.full(9, ep.actions[-1, 6]))
    assert ep.actions[-1, 6] == -1.0
    np.testing.assert_array_equal(w.action_mask, np.arange(H) < 5)
    np.testing.assert_array_equal(w.future_frame, ep.frames[-1])  # t+H clamped to the last frame


def test_first_step_repeats_frame_zero_as_history(episodes):
    w = WindowedDataset(episodes, horizon=H)[0]
    np.testing.assert_array_equal(w.frames[0], w.frames[1])


def test_pad_action_chunk_at_last_step_and_open_gripper():
    acts = np.arange(3 * 7, dtype=np.float32).reshape(3, 7)
    chunk, mask = pad_action_chunk(acts, 2, 4)
    np.testing.assert_array_equal(
        chunk, [acts[2], [0, 0, 0, 0, 0, 0, 20], [0, 0, 0, 0, 0, 0, 20], [0, 0, 0, 0, 0, 0, 20]]
    )
    np.testing.assert_array_equal(mask, [True, False, False, False])


def test_shuffling_is_a_function_of_seed_and_epoch(episodes):
    ds = WindowedDataset(episodes, horizon=H)
    a, b = ds.order(seed=0, epoch=0), ds.order(seed=0, epoch=0)
    np.testing.assert_array_equal(a, b)
    assert sorted(a) == list(range(len(ds)))
    assert not np.array_equal(a, ds.order(seed=1, epoch=0))
    assert not np.array_equal(a, ds.order(seed=0, epoch=1))
    again = WindowedDataset(episodes, horizon=H)  # a new dataset object, same order
    first = [bt.step.tolist() for bt in again.batches(8, seed=0)]
    assert first == [bt.step.tolist() for bt in ds.batches(8, seed=0)]


def test_batches_stack_arrays_and_drop_the_ragged_tail(episodes):
    ds = WindowedDataset(episodes, horizon=H)
    batches = list(ds.batches(16, seed=3))
    assert len(batches) == len(ds) // 16
    b = batches[0]
    assert b.frames.shape == (16, 2, 16, 16, 3) and b.frames.dtype == np.uint8
    assert b.future_frame.shape == (16, 16, 16, 3)
    assert b.actions.shape == (16, H, 7) and b.actions.dtype == np.float32
    assert b.action_mask.shape == (16, H) and len(b.instruction) == 16 and b.latents is None
    seen = np.concatenate([np.stack([x.episode, x.step], 1) for x in ds.batches(16, seed=3, drop_last=False)])
    assert len({tuple(r) for r in seen}) == len(ds)
    j = to_device(b)
    assert isinstance(j.actions, jax.Array) and j.actions.shape == (16, H, 7)
    assert float(j.actions.sum()) == pytest.approx(float(b.actions.sum()))
    assert j.instruction == b.instruction and j.latents is None


def test_latent_chunks_pass_through(episodes):
    lat = [np.full((ep.num_steps, H, 4), i, np.int32) for i, ep in enumerate(episodes)]
    ds = WindowedDataset(episodes, horizon=H, latents=lat)
    assert ds[25].latents.shape == (H, 4) and (ds[25].latents == 1).all()
    assert next(ds.batches(4, seed=0)).latents.shape == (4, H, 4)
    with pytest.raises(EpisodeError, match=r"latents\[1\]: expected \[T=9, H=14, C\]"):
        WindowedDataset(episodes, horizon=H, latents=[lat[0], lat[0], lat[2]])


def test_actionless_videos_and_mixed_inputs():
    vids = [make_episode(num_steps=6, size=16, seed=i, actions=False) for i in range(2)]
    ds = WindowedDataset(vids, horizon=H)
    assert ds[0].actions is None and next(ds.batches(4, seed=0)).actions is None
    with pytest.raises(EpisodeError, match="mixes episodes with and without actions"):
        WindowedDataset([vids[0], make_episode(num_steps=6, size=16)], horizon=H)
    with pytest.raises(EpisodeError, match="episode 1 .* frames are \\(32, 32\\)"):
        WindowedDataset([vids[0], make_episode(num_steps=6, size=32, actions=False)], horizon=H)


def test_clips_take_strided_frames_skip_short_episodes_and_batch_by_step():
    from vipra_jax.data.clips import ClipDataset

    eps = [make_episode(num_steps=10, size=32, seed=i) for i in range(3)] + [make_episode(num_steps=3, size=32)]
    clips = ClipDataset(eps, frames=4, stride=2)  # a clip spans 7 steps: 4 per 10-step episode, none from 3 steps
    assert len(clips) == 12 and clips.skipped == 1
    np.testing.assert_array_equal(clips.clip(1), eps[0].frames[[1, 3, 5, 7]])
    np.testing.assert_array_equal(clips.indices(5, 4, seed=0), clips.indices(5, 4, seed=0))  # a pure function
    epoch = np.concatenate([clips.indices(s, 4, seed=0) for s in range(3)])
    assert sorted(epoch) == list(range(12))  # 3 steps of 4 cover the epoch once
    assert clips.batch(3, 4, seed=0).shape == (4, 4, 32, 32, 3)
    with pytest.raises(EpisodeError, match=r"clips: episode 4 .*frames are \(64, 64\), episode 0 has \(32, 32\)"):
        ClipDataset([*eps, make_episode(num_steps=10, size=64)], frames=4)
