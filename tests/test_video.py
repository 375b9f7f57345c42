import hashlib

import cv2
import numpy as np
import pytest

from evals.video import filmstrip, read_video, tile, write_montage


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


def _episodes(b=4, t=9, size=16, seed=0):
    """Flat-coloured boxes that move, as a rendered scene: each episode its own colour and path."""
    rng = np.random.default_rng(seed)
    eps = np.full((b, t, size, size, 3), 30, np.uint8)
    for i in range(b):
        colour = rng.integers(60, 250, 3)
        for k in range(t):
            y, x = (k + 2 * i) % (size - 4), (3 * k + i) % (size - 4)
            eps[i, k, y : y + 4, x : x + 4] = colour
    return eps


def test_montage_is_h264_and_decodes_to_the_tiled_frames(tmp_path):
    eps = _episodes()
    labels = ["a ok", "b fail", "c ok", "d fail"]
    path = write_montage(tmp_path / "m.mp4", eps, fps=5, cols=2, labels=labels, scale=2)
    frames, codec, seconds = read_video(path)
    assert codec == "h264"
    assert path.read_bytes()[4:8] == b"ftyp"
    expected = np.stack([tile(eps[:, t], 2, labels, 2) for t in range(eps.shape[1])])
    assert frames.shape == expected.shape == (9, 64, 64, 3)
    err = np.abs(frames.astype(int) - expected.astype(int))
    assert err.mean() < 2.0 and np.percentile(err, 99) < 40, (err.mean(), np.percentile(err, 99))
    assert seconds == pytest.approx(9 / 5, abs=0.05)
    # the boxes move: decoded frame k matches tile k better than any other frame
    for k in range(9):
        dist = [np.abs(frames[k].astype(int) - e.astype(int)).mean() for e in expected]
        assert int(np.argmin(dist)) == k


def test_montage_bytes_are_the_same_for_the_same_frames(tmp_path):
    eps = _episodes(seed=1)
    a = write_montage(tmp_path / "a.mp4", eps, fps=5, cols=2).read_bytes()
    b = write_montage(tmp_path / "b.mp4", eps, fps=5, cols=2).read_bytes()
    assert hashlib.sha256(a).hexdigest() == hashlib.sha256(b).hexdigest()
    eps[0, 0, 0, 0] += 100
    assert write_montage(tmp_path / "c.mp4", eps, fps=5, cols=2).read_bytes() != a


def test_montage_of_odd_size_gets_one_black_row_and_column(tmp_path):
    eps = _episodes(b=3, t=4, size=15)  # 2 x 2 grid of 15 px tiles, scale 1: 30 x 30, even; 3 cols: 15 x 45
    frames, _, _ = read_video(write_montage(tmp_path / "o.mp4", eps, fps=5, cols=3, scale=1))
    assert frames.shape == (4, 16, 46, 3)
    assert frames[:, 15].mean() < 20 and frames[:, :, 45].mean() < 20  # the padding is black


def test_montage_refuses_bad_arrays(tmp_path):
    with pytest.raises(ValueError, match=r"episodes: expected uint8 \[B, T, H, W, 3\]"):
        write_montage(tmp_path / "x.mp4", np.zeros((2, 3, 8, 8), np.uint8))


def test_filmstrip_rows_and_columns():
    eps = np.zeros((3, 20, 8, 8, 3), np.uint8)
    assert filmstrip(eps, num_frames=5, scale=1).shape == (24, 40, 3)
