"""`vipra ingest`: LeRobot v2.1 / v3.0 datasets and SSv2-style video folders -> MCAP episode artifacts."""

import json

import cv2
import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest
from lerobot_fixtures import CAMERA, LABELS, TASKS, action, level, write_ssv2, write_v21, write_v30, write_video

from stages import cli
from stages.ingest import CODE, ingest_lerobot, ingest_videos
from vipra_jax import config as C
from vipra_jax.artifacts import Store
from vipra_jax.data import episode_paths, read_episode
from vipra_jax.data.ingest import prefetch
from vipra_jax.data.video_io import IngestError, resample_actions, resample_indices, square_resize

CFG = C.override(C.preset("tiny"), {"ingest.min_steps": 10, "data.image_size": 32})


def _decoded(path):
    cap = cv2.VideoCapture(str(path))
    out = []
    while True:
        ok, f = cap.read()
        if not ok:
            return np.stack(out)
        out.append(f[..., ::-1])


def _nearest(frames, candidates):
    """Index of the candidate frame closest to each frame (mean absolute difference)."""
    d = np.abs(frames[:, None].astype(np.float32) - candidates[None].astype(np.float32)).mean(axis=(2, 3, 4))
    return d.argmin(1)


def test_resampling_indices_and_actions():
    assert resample_indices(10, 10.0, 5.0).tolist() == [0, 2, 4, 6, 8]
    assert resample_indices(9, 15.0, 5.0).tolist() == [0, 3, 6]
    assert resample_indices(10, 12.0, 5.0).tolist() == [0, 2, 4, 7, 9]  # the frame at or before each 0.2 s tick
    assert resample_indices(3, 5.0, 5.0).tolist() == [0, 1, 2]
    a = np.arange(12, dtype=np.float32).reshape(6, 2)
    idx = np.array([0, 2, 4])
    np.testing.assert_array_equal(resample_actions(a, idx, "absolute", gripper_last=False), a[idx])
    delta = resample_actions(a, idx, "delta", gripper_last=True)
    np.testing.assert_array_equal(delta[:, 0], [0 + 2, 4 + 6, 8 + 10])  # deltas summed over each new step
    np.testing.assert_array_equal(delta[:, 1], [3, 7, 11])  # the gripper command at the end of the step
    with pytest.raises(IngestError, match="positive rates"):
        resample_indices(5, 0.0, 5.0)


def test_square_resize_keeps_the_centre():
    f = np.zeros((1, 40, 80, 3), np.uint8)
    f[:, :, 20:60] = 200  # the centre 40 x 40
    out = square_resize(f, 16)
    assert out.shape == (1, 16, 16, 3) and out.min() == 200


@pytest.mark.parametrize("writer", [write_v21, write_v30], ids=["v2.1", "v3.0"])
def test_lerobot_episodes_frames_actions_and_instructions_survive(tmp_path, writer):
    root = writer(tmp_path / "ds")
    store = Store(tmp_path / "store")
    art = ingest_lerobot(root, "demos", CFG, store, log=lambda s: None)
    paths = episode_paths(art.path / "episodes")
    lengths = (40, 36) if writer is write_v21 else (40, 36, 30)
    assert len(paths) == len(lengths) and art.metrics["skipped"] == 0
    assert art.config["source"]["version"] == ("v2.1" if writer is write_v21 else "v3.0")
    for ep, (path, n) in enumerate(zip(paths, lengths, strict=True)):
        e = read_episode(path)
        idx = np.arange(0, n, 2)  # 10 fps -> 5 fps
        assert e.num_steps == len(idx) and e.image_hw == (32, 32) and e.meta.fps == 5.0
        assert e.meta.instruction == TASKS[ep % 2]
        # the right source frames, cropped and resized: grey levels match and each frame is its source's nearest
        means = e.frames[:, 8:].mean(axis=(1, 2, 3))
        np.testing.assert_allclose(means, [level(ep, i) for i in idx], atol=5)
        if writer is write_v21:
            src = square_resize(_decoded(root / f"videos/chunk-000/{CAMERA}/episode_{ep:06d}.mp4"), 32)
            np.testing.assert_array_equal(_nearest(e.frames, src), idx)
        # delta actions summed over each pair of source steps, the gripper at the end of the pair
        src_a = np.stack([action(ep, i) for i in range(n)])
        np.testing.assert_allclose(e.actions[:, :6], src_a[idx, :6] + src_a[idx + 1, :6], atol=1e-6)
        np.testing.assert_array_equal(e.actions[:, 6], src_a[idx + 1, 6])
        np.testing.assert_array_equal(e.proprio[:, :2], np.stack([np.full(len(idx), ep), idx], 1))
    # the same dataset and config again: a cache hit, nothing rewritten
    assert ingest_lerobot(root, "demos", CFG, store, log=lambda s: None).id == art.id


def test_lerobot_as_actionless_videos_and_through_the_cli(tmp_path):
    root = write_v30(tmp_path / "ds")
    store = tmp_path / "store"
    argv = ["ingest", "lerobot", str(root), "--store", str(store), "--preset", "tiny", "--ingest.keep_actions", "false"]
    assert cli.main(argv) == 0
    art = Store(store).latest("videos")
    e = read_episode(episode_paths(art.path / "episodes")[0])
    assert e.actions is None and e.num_steps == 20 and e.image_hw == (64, 64)


def test_lerobot_bad_input_is_named(tmp_path, capsys):
    root = write_v21(tmp_path / "ds", lengths=(40, 36, 12))
    store = Store(tmp_path / "store")
    with pytest.raises(IngestError, match="camera 'observation.images.wrist' is not a video/image feature"):
        ingest_lerobot(root, "demos", C.override(CFG, {"ingest.camera": "observation.images.wrist"}), store)
    with pytest.raises(IngestError, match="action key 'act' is not a feature"):
        ingest_lerobot(root, "demos", C.override(CFG, {"ingest.action_key": "act"}), store)
    # episode 1's video cannot be decoded, episode 2 is too short after resampling (6 steps < 10)
    (root / f"videos/chunk-000/{CAMERA}/episode_000001.mp4").write_bytes(b"\x00" * 4096)
    art = ingest_lerobot(root, "demos", CFG, store, log=lambda s: None)
    assert art.metrics["episodes"] == 1 and art.metrics["skipped"] == 2
    reasons = art.metrics["skipped_reasons"]
    assert "episode_000001.mp4: OpenCV cannot open this video" in reasons[0] or "undecodable video" in reasons[0]
    assert "6 steps after resampling" in reasons[1] and "ingest.min_steps=10" in reasons[1]
    with pytest.raises(IngestError, match="episode_000001.mp4"):
        ingest_lerobot(root, "demos", C.override(CFG, {"ingest.on_error": "refuse"}), store, log=lambda s: None)
    # an unreadable parquet is named and skipped; the CLI reports errors in one line and exits 2
    (root / "data/chunk-000/episode_000000.parquet").write_bytes(b"PAR1 not really")
    cfg = C.override(CFG, {"ingest.on_error": "refuse"})
    with pytest.raises(IngestError, match="episode_000000.parquet: unreadable parquet"):
        ingest_lerobot(root, "demos", cfg, store, log=lambda s: None)
    (root / "meta/info.json").write_text(json.dumps({"codebase_version": "v1.6"}))
    assert cli.main(["ingest", "lerobot", str(root), "--store", str(tmp_path / "store")]) == 2
    assert "codebase_version 'v1.6'" in capsys.readouterr().err
    assert len(Store(tmp_path / "store").list("demos")) == 1  # nothing half-written by the failures


def test_v30_episodes_are_sliced_out_of_shared_files(tmp_path):
    root = write_v30(tmp_path / "ds")
    t = pq.read_table(root / "meta/episodes/chunk-000/file-000.parquet").to_pylist()
    assert [r["dataset_from_index"] for r in t] == [0, 40, 76]
    art = ingest_lerobot(root, "videos", CFG, Store(tmp_path / "s"), log=lambda s: None)
    e = read_episode(episode_paths(art.path / "episodes")[2])  # frames 76.. of the shared mp4
    np.testing.assert_allclose(e.frames[:, 8:].mean(axis=(1, 2, 3)), [level(2, i) for i in range(0, 30, 2)], atol=5)


def test_ssv2_folder_labels_stride_and_a_missing_clip(tmp_path):
    clips_dir, labels = write_ssv2(tmp_path / "clips")
    rows = json.loads(labels.read_text()) + [{"id": "55", "label": "a clip nobody recorded", "template": "x"}]
    labels.write_text(json.dumps(rows))
    art = ingest_videos(clips_dir, labels, CFG, Store(tmp_path / "s"), log=lambda s: None)
    assert art.metrics["episodes"] == 2 and art.metrics["skipped"] == 1
    assert "55.{webm,mp4,avi}: no video file" in art.metrics["skipped_reasons"][0]
    eps = [read_episode(p) for p in episode_paths(art.path / "episodes")]
    # clips in id order (7 before 101); stride 2 keeps frames 0, 2, ...; 12 fps / 2 = 6 fps
    assert [e.meta.instruction for e in eps] == [LABELS[1]["label"], LABELS[0]["label"]]
    assert [e.num_steps for e in eps] == [17, 20] and eps[0].meta.fps == 6.0
    assert eps[0].actions is None and eps[0].meta.embodiment == "human"
    np.testing.assert_allclose(
        eps[1].frames[:, 8:].mean(axis=(1, 2, 3)), [level(0, i) for i in range(0, 40, 2)], atol=5
    )
    templ = ingest_videos(
        clips_dir, labels, C.override(CFG, {"ingest.use_template": True}), Store(tmp_path / "t"), log=lambda s: None
    )
    first = read_episode(episode_paths(templ.path / "episodes")[0])
    assert first.meta.instruction == "Lifting something"
    with pytest.raises(IngestError, match="entry 0 has no 'id' and 'label'"):
        labels.write_text(json.dumps([{"name": "x"}]))
        ingest_videos(clips_dir, labels, CFG, Store(tmp_path / "u"))


def test_a_short_clip_and_an_undecodable_one_are_skipped(tmp_path):
    clips_dir, labels = write_ssv2(tmp_path / "clips", lengths=(40, 12))  # 12 frames -> 6 steps < 10
    write_video(clips_dir / "9.mp4", [np.zeros((8, 8, 3), np.uint8)] * 30, 12.0)
    (clips_dir / "9.mp4").write_bytes(b"garbage")
    labels.write_text(json.dumps(LABELS + [{"id": "9", "label": "broken", "template": "broken"}]))
    art = ingest_videos(clips_dir, labels, CFG, Store(tmp_path / "s"), log=lambda s: None)
    assert art.metrics["episodes"] == 1 and art.metrics["skipped"] == 2
    assert any("9.mp4" in r for r in art.metrics["skipped_reasons"])
    assert any("6 steps after resampling" in r for r in art.metrics["skipped_reasons"])


def test_prefetch_is_bounded_and_passes_errors_on():
    produced = []

    def source():
        for i in range(10):
            produced.append(i)
            yield i

    it = prefetch(source(), depth=2)
    assert next(it) == 0
    import time

    time.sleep(0.3)
    assert len(produced) <= 4  # one taken, two queued, one waiting to be put
    assert list(it) == list(range(1, 10))

    def failing():
        yield 1
        raise IngestError("boom")

    with pytest.raises(IngestError, match="boom"):
        list(prefetch(failing(), depth=2))


def _damage_video_stream(path):
    """Zero an mp4's media data: the container still opens (frame count and all) but no frame decodes, as an AV1
    file does on an OpenCV without an AV1 decoder."""
    b = bytearray(path.read_bytes())
    i = b.find(b"mdat")
    size = int.from_bytes(b[i - 4 : i], "big")
    b[i + 4 : i - 4 + size] = bytes(size - 8)
    path.write_bytes(bytes(b))


def test_an_edited_dataset_misses_the_cache_and_force_rebuilds(tmp_path):
    root = write_v21(tmp_path / "ds")
    store = Store(tmp_path / "store")
    art = ingest_lerobot(root, "demos", CFG, store, log=lambda s: None)
    assert read_episode(episode_paths(art.path / "episodes")[0]).meta.instruction == TASKS[0]
    # one task string edited in place, same length: the file's size (and listing) do not change (tasks.jsonl: the
    # episode's task as lerobot reads it, through task_index)
    eps = root / "meta/tasks.jsonl"
    before = eps.stat().st_size
    edited = TASKS[0][:-1] + ("X" if TASKS[0][-1] != "X" else "Y")
    eps.write_text(eps.read_text().replace(TASKS[0], edited))
    assert eps.stat().st_size == before
    again = ingest_lerobot(root, "demos", CFG, store, log=lambda s: None)
    assert again.id != art.id
    assert read_episode(episode_paths(again.path / "episodes")[0]).meta.instruction == edited
    # --force rebuilds the same id (same content) and says so
    lines = []
    assert cli.main(["ingest", "lerobot", str(root), "--kind", "demos", "--store", str(store.root), "--force",
                     "--ingest.min_steps", "10", "--data.image_size", "32"]) == 0  # fmt: skip
    forced = store.latest("demos")
    assert forced.id == again.id and forced.manifest["created"] >= again.manifest["created"]
    assert ingest_lerobot(root, "demos", CFG, store, log=lines.append).id == again.id and "cache hit" in lines[-1]


def test_ingested_episodes_carry_camera_robot_type_and_unknown_success(tmp_path):
    root = write_v30(tmp_path / "ds")
    art = ingest_lerobot(root, "demos", CFG, Store(tmp_path / "store"), log=lambda s: None)
    e = read_episode(episode_paths(art.path / "episodes")[0])
    assert e.meta.camera == "cam"  # observation.images.cam
    assert e.meta.embodiment == "widowx"  # info.json's robot_type
    assert e.meta.success is None  # LeRobot does not say
    index = json.loads((art.path / "index.json").read_text())
    assert {(r["camera"], r["embodiment"], r["success"]) for r in index} == {("cam", "widowx", None)}
    over = C.override(CFG, {"ingest.embodiment": "bridge_widowx"})
    art2 = ingest_lerobot(root, "demos", over, Store(tmp_path / "store"), log=lambda s: None)
    assert read_episode(episode_paths(art2.path / "episodes")[1]).meta.embodiment == "bridge_widowx"


def test_every_episode_of_an_undecodable_shared_video_is_named_undecodable(tmp_path):
    root = write_v30(tmp_path / "ds")
    _damage_video_stream(root / f"videos/{CAMERA}/chunk-000/file-000.mp4")
    with pytest.raises(IngestError, match="no episode could be ingested") as e:
        ingest_lerobot(root, "videos", CFG, Store(tmp_path / "s"), log=lambda s: None)
    assert "3 skipped" in str(e.value)
    reasons = []
    with pytest.raises(IngestError):
        ingest_lerobot(root, "videos", CFG, Store(tmp_path / "s"), log=reasons.append)
    skipped = [r for r in reasons if r.startswith("[ingest] skipped")]
    assert len(skipped) == 3  # all three episodes of the file, none "ends at frame 0"
    for r in skipped:
        assert "file-000.mp4: undecodable video (codec FMP4): not one frame decodes" in r, r  # mp4v reads as FMP4
        assert "ends at frame" not in r


def test_demo_actions_must_have_the_declared_dimension(tmp_path):
    root = write_v21(tmp_path / "ds")
    cfg = C.override(CFG, {"data.action_dim": 6, "ingest.on_error": "refuse"})
    with pytest.raises(IngestError, match=r"episode_000000: actions \(action\) have \(7,\) dimensions per step, but "
                       r"data.action_dim is 6"):  # fmt: skip
        ingest_lerobot(root, "demos", cfg, Store(tmp_path / "s"), log=lambda s: None)
    assert not Store(tmp_path / "s").list("demos")


def test_an_empty_or_malformed_episodes_index_names_the_file(tmp_path, capsys):
    root = write_v21(tmp_path / "ds")
    index = root / "meta/episodes.jsonl"
    index.write_text("")
    assert cli.main(["ingest", "lerobot", str(root), "--store", str(tmp_path / "s")]) == 2
    assert capsys.readouterr().err.strip().splitlines()[-1] == (
        f"error: {index}: lists no episodes (empty); expected one JSON object per line, each with its episode_index"
    )
    index.write_text('{"tasks": ["x"], "length": 4}\n')
    with pytest.raises(IngestError, match=r"episodes\.jsonl: entry 1: expected an object with an integer episode_in"):
        ingest_lerobot(root, "videos", CFG, Store(tmp_path / "s"), log=lambda s: None)
    v30 = write_v30(tmp_path / "v30")
    (table,) = (v30 / "meta/episodes").glob("chunk-*/file-*.parquet")
    t = pq.read_table(table)
    pq.write_table(t.slice(0, 0), table)
    with pytest.raises(IngestError, match=rf"{table}: lists no episodes \(empty\); expected one row per episode"):
        ingest_lerobot(v30, "videos", CFG, Store(tmp_path / "s"), log=lambda s: None)


@pytest.mark.parametrize("version", ["v3.0", "v2.1"])
def test_the_tasks_table_is_the_source_of_truth_and_a_disagreement_is_said(tmp_path, version):
    """lerobot reads an episode's task through the data's task_index in tasks.parquet / tasks.jsonl; so do we."""
    root = (write_v30 if version == "v3.0" else write_v21)(tmp_path / "ds")
    edited = ["put the eggplant in the basket", TASKS[1]]
    if version == "v3.0":
        pq.write_table(pa.table({"task_index": [0, 1], "__index_level_0__": edited}), root / "meta/tasks.parquet")
    else:
        (root / "meta/tasks.jsonl").write_text(
            "".join(json.dumps({"task_index": i, "task": t}) + "\n" for i, t in enumerate(edited))
        )
    said = []
    art = ingest_lerobot(root, "demos", CFG, Store(tmp_path / "s"), log=said.append)
    got = [read_episode(p).meta.instruction for p in episode_paths(art.path / "episodes")]
    assert got[0] == edited[0] and got[1] == TASKS[1]
    table = "tasks.parquet" if version == "v3.0" else "tasks.jsonl"
    notes = [s for s in said if "says" in s]
    assert len(notes) == len(got[::2]) and notes[0] == (
        f"[ingest] {root}: episode 0: meta/{table} says {edited[0]!r} (task_index 0), the episodes index says "
        f"{TASKS[0]!r}; using meta/{table}, as lerobot does"
    )


@pytest.mark.parametrize("version", ["v3.0", "v2.1"])
def test_our_own_videos_export_ingests_back_with_no_flags(tmp_path, capsys, version):
    from episodes import make_episode

    from vipra_jax.data import encode_episode

    store = Store(tmp_path / "store")
    eps = [make_episode(12, 32, seed=i, actions=False, proprio_dim=0) for i in range(2)]

    def produce(d):
        (d / "episodes").mkdir()
        for i, e in enumerate(eps):
            (d / f"episodes/videos_{i:06d}.mcap").write_bytes(encode_episode(e))
        return {}

    art, _ = store.build("videos", 1, {"test": "reingest"}, {}, 0, produce, code=CODE)
    out = tmp_path / "exported"
    assert cli.main(["export", "lerobot", art.id, str(out), "--version", version, "--store", str(store.root)]) == 0
    info = json.loads((out / "meta/info.json").read_text())
    assert "source" not in info  # lerobot 0.6.1 warned `Unknown fields in DatasetInfo: ['source']`
    provenance = json.loads((out / "meta/vipra_source.json").read_text())
    assert provenance == {"source": f"vipra-jax videos/{art.id}", "payload_digest": art.manifest["payload_digest"]}
    capsys.readouterr()
    argv = ["ingest", "lerobot", str(out), "--store", str(tmp_path / "s2"), "--preset", "tiny"]
    assert cli.main([*argv, "--data.image_size", "32", "--ingest.min_steps", "10"]) == 0
    err = capsys.readouterr().err
    assert "no action feature 'action': the episodes are read without actions" in err
    assert "no state feature 'observation.state': the episodes are read without states" in err
    back = [read_episode(p) for p in episode_paths(Store(tmp_path / "s2").latest("videos").path / "episodes")]
    assert [b.num_steps for b in back] == [12, 12] and all(b.actions is None and b.proprio is None for b in back)
    # demos still need their actions, and a key set by hand must be there
    assert cli.main([*argv, "--kind", "demos"]) == 2
    assert "action key 'action' is not a feature" in capsys.readouterr().err
    assert cli.main([*argv, "--ingest.state_key", "observation.joints"]) == 2
    assert "state key 'observation.joints' is not a feature" in capsys.readouterr().err
