import cv2
import numpy as np
import pytest

from evals.video import filmstrip, tile, write_montage


def test_tile_places_each_episode_in_its_cell():
    frames = np.zeros((5, 4, 6, 3), np.uint8)
    for i in range(5):
        frames[i] = 40 * (i + 1)
    big = tile(frames, cols=3)
    assert big.shape == (2 * 4, 3 * 6, 3)
    assert big[0, 0, 0] == 40 and big[0, 6, 0] == 80 and big[4, 0, 0] == 160 and big[4, 6, 0] == 200
    assert big[4, 12, 0] == 0  # the sixth cell is empty


def test_montage_mp4_has_every_frame(tmp_path):
    rng = np.random.default_rng(0)
    episodes = np.zeros((4, 7, 16, 16, 3), np.uint8)
    episodes[..., 1] = np.linspace(0, 240, 7).astype(np.uint8)[None, :, None, None]  # green ramps up over time
    episodes += rng.integers(0, 5, episodes.shape, dtype=np.uint8)
    path = write_montage(tmp_path / "m.mp4", episodes, fps=5, cols=2, scale=2)
    cap = cv2.VideoCapture(str(path))
    frames = []
    while True:
        ok, f = cap.read()
        if not ok:
            break
        frames.append(f)
    cap.release()
    assert len(frames) == 7 and frames[0].shape == (2 * 16 * 2, 2 * 16 * 2, 3)
    greens = [f[..., 1].mean() for f in frames]
    assert greens[-1] > greens[0] + 150  # the video shows the ramp (BGR channel 1 is green)


def test_montage_refuses_bad_arrays(tmp_path):
    with pytest.raises(ValueError, match=r"episodes: expected uint8 \[B, T, H, W, 3\]"):
        write_montage(tmp_path / "x.mp4", np.zeros((2, 3, 8, 8), np.uint8))


def test_filmstrip_rows_and_columns():
    eps = np.zeros((3, 20, 8, 8, 3), np.uint8)
    assert filmstrip(eps, num_frames=5, scale=1).shape == (24, 40, 3)
