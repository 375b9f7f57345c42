import json

import numpy as np
import pytest
import toy_stages
from toy_stages import STATS, VIDEOS

from stages.runner import Payload, Stage, build
from vipra_jax import config as C
from vipra_jax.artifacts import ArtifactError, Store
from vipra_jax.config import ConfigError
from vipra_jax.data import read_episode

TINY = C.override(C.preset("tiny"), {"collect.video_episodes_per_task": 3, "data.image_size": 16})


@pytest.fixture(autouse=True)
def _reset_calls():
    toy_stages.CALLS.clear()


def test_build_then_reuse_then_force(tmp_path):
    store = Store(tmp_path)
    art = build(VIDEOS, TINY, 0, store)
    assert art.files == [f"episodes/episode_{i:06d}.mcap" for i in range(3)]
    assert read_episode(art.file("episodes/episode_000001.mcap")).frames.shape == (6, 16, 16, 3)
    assert art.config == {"data": C.to_dict(TINY.data), "collect": C.to_dict(TINY.collect)}
    assert art.metrics["episodes"] == 3
    assert build(VIDEOS, TINY, 0, store).id == art.id and toy_stages.CALLS == ["toy_videos"]
    assert build(VIDEOS, TINY, 0, store, force=True).id == art.id and toy_stages.CALLS == ["toy_videos"] * 2


def test_id_covers_only_the_declared_sections(tmp_path):
    store = Store(tmp_path)
    base = build(VIDEOS, TINY, 0, store).id
    assert build(VIDEOS, C.override(TINY, {"latent.lr": 0.5}), 0, store).id == base  # not a section it reads
    assert build(VIDEOS, C.override(TINY, {"collect.video_episodes_per_task": 2}), 0, store).id != base
    assert build(VIDEOS, TINY, 1, store).id != base


def test_inputs_resolve_to_latest_or_by_id(tmp_path):
    store = Store(tmp_path)
    first = build(VIDEOS, TINY, 0, store)
    second = build(VIDEOS, TINY, 1, store)
    stats_latest = build(STATS, TINY, 0, store)
    assert stats_latest.inputs == {"videos": second.id}
    stats_first = build(STATS, TINY, 0, store, inputs={"videos": first.id[:8]})
    assert stats_first.inputs == {"videos": first.id} and stats_first.id != stats_latest.id
    table = np.load(stats_first.file("table/means.npy"))
    np.testing.assert_allclose(table, json.loads(stats_first.file("stats.json").read_text())["means"], rtol=1e-6)


def test_input_errors_are_clear(tmp_path):
    store = Store(tmp_path)
    with pytest.raises(ArtifactError, match="toy_videos: no artifact in .*build it first"):
        build(STATS, TINY, 0, store)
    build(VIDEOS, TINY, 0, store)
    with pytest.raises(ArtifactError, match="--input demos: stage toy_stats has no such input; its inputs: videos"):
        build(STATS, TINY, 0, store, inputs={"demos": "latest"})
    with pytest.raises(ArtifactError, match="toy_videos/beef: no artifact id starts with this"):
        build(STATS, TINY, 0, store, inputs={"videos": "beef"})


def test_rebuilding_in_a_fresh_store_gives_identical_payloads(tmp_path):
    a = build(STATS, TINY, 0, Store(tmp_path / "a"), inputs={"videos": build(VIDEOS, TINY, 4, Store(tmp_path / "a"))})
    b = build(STATS, TINY, 0, Store(tmp_path / "b"), inputs={"videos": build(VIDEOS, TINY, 4, Store(tmp_path / "b"))})
    assert a.id == b.id and a.manifest["payload_digest"] == b.manifest["payload_digest"]
    assert a.manifest["files"] == b.manifest["files"]


def test_payload_paths_must_stay_inside_the_artifact(tmp_path):
    evil = Stage("evil", 1, ("data",), {}, lambda cfg, inputs, seed: Payload({"../escape.txt": b"x"}))
    with pytest.raises(ArtifactError, match="payload file '../escape.txt': expected a relative path"):
        build(evil, TINY, 0, Store(tmp_path / "store"))
    assert not (tmp_path / "escape.txt").exists() and Store(tmp_path / "store").list() == []


def test_stage_refuses_unknown_sections():
    with pytest.raises(ConfigError, match="sections \\['trainer'\\] are not config sections"):
        Stage("bad", 1, ("trainer",), {}, lambda *a: None)


def test_main_builds_prints_path_and_refuses_bad_keys(tmp_path, capsys):
    store = str(tmp_path)
    assert (
        VIDEOS.main(["--preset", "tiny", "--collect.video_episodes_per_task", "2", "--seed", "3", "--store", store])
        == 0
    )
    out, err = capsys.readouterr()
    path = out.strip()
    assert path.startswith(store) and "[toy_videos] built" in err
    assert VIDEOS.main(["--collect.video_episodes_per_task=2", "--seed", "3", "--store", store]) == 0
    assert capsys.readouterr().err.startswith("[toy_videos] cache hit")
    assert STATS.main(["--store", store, "--input", f"videos={path[-16:]}"]) == 0
    assert json.loads((tmp_path / "toy_stats").glob("*/stats.json").__next__().read_text())["means"]
    assert VIDEOS.main(["--collect.video_episodes", "2", "--store", store]) == 2
    assert "collect.video_episodes: unknown key (did you mean 'video_episodes_per_task'?)" in capsys.readouterr().err
    assert STATS.main(["--store", store, "--input", "videos"]) == 2
    assert "expected ROLE=ID" in capsys.readouterr().err
    assert VIDEOS.main(["--print-config", "--data.image_size", "32"]) == 0
    assert json.loads(capsys.readouterr().out)["data"]["image_size"] == 32


def test_optional_inputs_are_taken_only_when_given(tmp_path):
    store = Store(tmp_path)
    vids = build(VIDEOS, TINY, 0, store)
    other = build(VIDEOS, C.override(TINY, {"collect.video_episodes_per_task": 2}), 0, store)
    seen = []

    def run(cfg, inputs, seed):
        seen.append(sorted(inputs))
        return Payload(files={"n.json": json.dumps(sorted(inputs)).encode()})

    report = Stage("toy_report", 1, (), {"a": "toy_videos", "b": "toy_videos"}, run, optional=("b",))
    only_a = build(report, TINY, 0, store, {"a": vids})
    both = build(report, TINY, 0, store, {"a": vids, "b": other})
    assert seen == [["a"], ["a", "b"]]  # b was not filled in with the latest toy_videos
    assert only_a.inputs == {"a": vids.id} and both.inputs == {"a": vids.id, "b": other.id}
    assert only_a.id != both.id
    with pytest.raises(ConfigError, match="optional roles \\['c'\\]"):
        Stage("toy_bad", 1, (), {"a": "toy_videos"}, run, optional=("c",))


def test_compare_stores_names_the_artifact_and_file_that_differ(tmp_path):
    from stages.pipeline import compare_stores

    a, b = Store(tmp_path / "a"), Store(tmp_path / "b")
    for s in (a, b):
        build(STATS, TINY, 0, s, {"videos": build(VIDEOS, TINY, 0, s)})
    assert compare_stores(a, b) == []  # created, host and build_seconds differ and are ignored
    stats_b = b.latest("toy_stats")
    manifest = json.loads((stats_b.path / "manifest.json").read_text())
    manifest["files"]["stats.json"]["sha256"] = "0" * 64
    manifest["metrics"]["mean"] = -1.0
    manifest["metrics"]["time/run_seconds"] = 99.0  # timings are not compared
    (stats_b.path / "manifest.json").write_text(json.dumps(manifest))
    diffs = compare_stores(a, b)
    assert len(diffs) == 2, diffs
    assert diffs[0].startswith(f"toy_stats/{stats_b.id}: file stats.json differs")
    assert "field 'metrics' differs" in diffs[1]
    build(VIDEOS, C.override(TINY, {"collect.video_episodes_per_task": 2}), 0, a)
    assert any("only in" in d and d.startswith("toy_videos/") for d in compare_stores(a, b))
