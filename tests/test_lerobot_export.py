"""`vipra export lerobot`: the project's episodes as a LeRobot v3.0 / v2.1 dataset, read back by the ingester."""

import json

import numpy as np
import pyarrow.parquet as pq
import pytest
from episodes import make_episode

from stages import cli
from stages.ingest import CODE, ingest_lerobot
from vipra_jax import config as C
from vipra_jax.artifacts import Store
from vipra_jax.data import encode_episode, episode_paths, read_episode
from vipra_jax.data.episode import Episode, EpisodeMeta

CFG = C.override(C.preset("tiny"), {"ingest.min_steps": 10, "data.image_size": 32})
INSTRUCTIONS = ["put carrot on plate", "stack the green block on the yellow block", "put carrot on plate"]


@pytest.fixture(scope="module")
def demos(tmp_path_factory):
    """A demos artifact of three 20-step, 32 px episodes with 7-D actions and 8-D proprio."""
    eps = []
    for i, text in enumerate(INSTRUCTIONS):
        e = make_episode(20 + 2 * i, 32, seed=i)
        meta = EpisodeMeta("carrot", text, "widowx250s", 5.0, i, i % 2 == 0)
        eps.append(Episode(e.frames, e.actions, e.proprio, meta))
    store = Store(tmp_path_factory.mktemp("store"))

    def produce(d):
        (d / "episodes").mkdir()
        for i, e in enumerate(eps):
            (d / f"episodes/demos_{i:06d}.mcap").write_bytes(encode_episode(e))
        (d / "index.json").write_text(json.dumps([{"file": f"episodes/demos_{i:06d}.mcap"} for i in range(3)]))
        return {"episodes": 3}

    art, _ = store.build("demos", 1, {"test": "export"}, {}, 0, produce, code=CODE)
    return store, art, eps


@pytest.mark.parametrize("version", ["v3.0", "v2.1"])
def test_export_round_trips_through_our_ingester(tmp_path, demos, version):
    store, art, eps = demos
    out = tmp_path / "lerobot"
    argv = ["export", "lerobot", art.id, str(out), "--version", version, "--store", str(store.root)]
    assert cli.main(argv) == 0
    info = json.loads((out / "meta/info.json").read_text())
    assert info["codebase_version"] == version and info["fps"] == 5.0 and info["robot_type"] == "widowx250s"
    assert info["total_episodes"] == 3 and info["total_frames"] == 20 + 22 + 24 and info["total_tasks"] == 2
    assert info["features"]["action"]["shape"] == [7] and info["features"]["observation.state"]["shape"] == [8]
    stats = (
        json.loads((out / "meta/stats.json").read_text())
        if version == "v3.0"
        else json.loads((out / "meta/episodes_stats.jsonl").read_text().splitlines()[0])["stats"]
    )
    want = np.concatenate([e.actions for e in eps]) if version == "v3.0" else eps[0].actions
    np.testing.assert_allclose(stats["action"]["mean"], want.mean(0), rtol=1e-5, atol=1e-7)
    assert np.array(stats["observation.images.3rd_view"]["mean"]).shape == (3, 1, 1)
    if version == "v3.0":  # pandas' layout of tasks.parquet: the strings are the index
        t = pq.read_table(out / "meta/tasks.parquet")
        assert t.column("__index_level_0__").to_pylist() == INSTRUCTIONS[:2]
        assert json.loads(t.schema.metadata[b"pandas"])["index_columns"] == ["__index_level_0__"]

    back = ingest_lerobot(out, "demos", CFG, Store(tmp_path / "s2"), log=lambda s: None)
    paths = episode_paths(back.path / "episodes")
    assert len(paths) == 3 and back.metrics["skipped"] == 0
    for p, e in zip(paths, eps, strict=True):
        r = read_episode(p)
        assert r.num_steps == e.num_steps and r.meta.instruction == e.meta.instruction
        assert r.meta.embodiment == "widowx250s" and r.meta.camera == "3rd_view"
        np.testing.assert_array_equal(r.actions, e.actions)  # exact through parquet (5 Hz -> 5 Hz: no resampling)
        np.testing.assert_array_equal(r.proprio, e.proprio)
        err = np.abs(r.frames.astype(np.int16) - e.frames.astype(np.int16))
        assert err.mean() < 6, err.mean()  # MPEG-4 part 2 at 32 px: lossy, but the same pictures


def test_export_refuses_a_non_empty_output_directory(tmp_path, demos):
    store, art, _ = demos
    out = tmp_path / "taken"
    out.mkdir()
    (out / "keep.txt").write_text("mine")
    assert cli.main(["export", "lerobot", art.id, str(out), "--store", str(store.root)]) == 2
    assert [p.name for p in out.iterdir()] == ["keep.txt"]  # nothing written, nothing lost
    assert not list(tmp_path.glob(".taken.*"))  # no temporary directory left behind
