import importlib.util
import json
import sys

import numpy as np
import pytest
import toy_stages
from toy_stages import STATS, VIDEOS

from stages.runner import Payload, Stage, build
from vipra_jax import code_version as code_lib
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
    assert build(VIDEOS, C.override(TINY, {"latent.optim.lr": 0.5}), 0, store).id == base  # not a section it reads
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


def test_stage_refuses_unknown_config_and_runtime_parts():
    with pytest.raises(ConfigError, match="stage bad: reads trainer: unknown key"):
        Stage("bad", 1, ("trainer",), {}, lambda *a: None)
    with pytest.raises(
        ConfigError, match="stage bad: reads latent.lr: unknown key \\(did you mean latent.optim.lr\\?\\)"
    ):
        Stage("bad", 1, ("latent.lr",), {}, lambda *a: None)
    with pytest.raises(ConfigError, match="reads latent.runtime.stream: a runtime part never enters an artifact id"):
        Stage("bad", 1, ("latent.runtime.stream",), {}, lambda *a: None)
    with pytest.raises(ConfigError, match="excludes \\['latent.label_batch'\\] lie outside what it reads"):
        Stage("bad", 1, ("data",), {}, lambda *a: None, excludes=("latent.label_batch",))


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
    assert (
        "collect.video_episodes: unknown key (did you mean collect.video_episodes_per_task?)" in capsys.readouterr().err
    )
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
    from vipra_jax.artifacts import MANIFEST_DIGEST, manifest_digest_line, payload_digest

    a, b = Store(tmp_path / "a"), Store(tmp_path / "b")
    for s in (a, b):
        build(STATS, TINY, 0, s, {"videos": build(VIDEOS, TINY, 0, s)})
    assert compare_stores(a, b) == []  # created, host and build_seconds differ and are ignored
    stats_b = b.latest("toy_stats")
    manifest = json.loads((stats_b.path / "manifest.json").read_text())
    manifest["files"]["stats.json"]["sha256"] = "0" * 64
    manifest["payload_digest"] = payload_digest(manifest["files"])  # else the store refuses the edited manifest
    manifest["metrics"]["mean"] = -1.0
    manifest["metrics"]["time/run_seconds"] = 99.0  # timings are not compared
    (stats_b.path / "manifest.json").write_text(json.dumps(manifest))
    (stats_b.path / MANIFEST_DIGEST).write_text(manifest_digest_line((stats_b.path / "manifest.json").read_bytes()))
    diffs = compare_stores(a, b)
    assert len(diffs) == 3, diffs  # the file, the payload digest over the files' hashes, the metrics
    assert diffs[0].startswith(f"toy_stats/{stats_b.id}: file stats.json differs")
    assert sum("field 'payload_digest' differs" in d for d in diffs) == 1
    assert sum("field 'metrics' differs" in d for d in diffs) == 1
    build(VIDEOS, C.override(TINY, {"collect.video_episodes_per_task": 2}), 0, a)
    assert any("only in" in d and d.startswith("toy_videos/") for d in compare_stores(a, b))


# ---------------------------------------------------------------------------------------------- code versions
SOURCE_A = """import json

from stages.runner import Payload

K = 1


def run(cfg, inputs, seed, work_dir=None):
    WORK_DIRS.append(work_dir)
    return Payload(files={"a.json": json.dumps({"k": K, "seed": seed}).encode()})


WORK_DIRS = []
"""
SOURCE_B = """import json

from stages.runner import Payload


def run(cfg, inputs, seed):
    a = json.loads(inputs["a"].file("a.json").read_text())
    return Payload(files={"b.json": json.dumps({"k2": 2 * a["k"]}).encode()})
"""


def _module(path, source: str, monkeypatch):
    """`source` written to `path` and imported afresh under the file's name (as an edited stage would be)."""
    path.write_text(source)
    spec = importlib.util.spec_from_file_location(path.stem, path)
    mod = importlib.util.module_from_spec(spec)
    monkeypatch.setitem(sys.modules, path.stem, mod)
    spec.loader.exec_module(mod)
    return mod


def _stages(mod_a, mod_b):
    a = Stage("toy_a", 1, ("data",), {}, mod_a.run, resumable=True)
    return a, Stage("toy_b", 1, ("data",), {"a": "toy_a"}, mod_b.run)


def test_stage_code_is_its_module_and_the_package_modules_it_imports():
    code = VIDEOS.code
    assert code.module == "toy_stages" and code == STATS.code
    assert {"toy_stages", "stages.runner", "vipra_jax.artifacts", "vipra_jax.data.mcap_io"} <= set(code.modules)
    assert "episodes" not in code.modules  # a test helper, not a package module
    assert code.version == code_lib.of_module("toy_stages").version


def test_a_source_edit_moves_its_stage_and_downstream_ids_not_an_unrelated_one(tmp_path, monkeypatch):
    store = Store(tmp_path / "store")
    path_a, path_b = tmp_path / "toy_code_a.py", tmp_path / "toy_code_b.py"
    mod_b = _module(path_b, SOURCE_B, monkeypatch)
    stage_a, stage_b = _stages(_module(path_a, SOURCE_A, monkeypatch), mod_b)
    a0 = build(stage_a, TINY, 0, store)
    b0 = build(stage_b, TINY, 0, store, {"a": a0})
    c0 = build(VIDEOS, TINY, 0, store)
    assert a0.manifest["code"] == stage_a.code.record() and a0.code.module == "toy_code_a"

    # A comment or docstring is not code: same id, a cache hit.
    commented = _module(path_a, '"""A docstring."""\n' + SOURCE_A.replace("K = 1", "K = 1  # why"), monkeypatch)
    assert _stages(commented, mod_b)[0].code == stage_a.code
    assert build(_stages(commented, mod_b)[0], TINY, 0, store).id == a0.id

    # A real edit: a new id for the stage and for what uses it, none for the unrelated stage.
    edited_a, _ = _stages(_module(path_a, SOURCE_A.replace("K = 1", "K = 2"), monkeypatch), mod_b)
    a1 = build(edited_a, TINY, 0, store)
    b1 = build(stage_b, TINY, 0, store, {"a": a1})
    assert a1.id != a0.id and b1.id != b0.id and stage_b.code.version == b0.code.version
    assert json.loads(b1.file("b.json").read_text()) == {"k2": 4}
    assert build(VIDEOS, TINY, 0, store).id == c0.id
    assert len(store.list("toy_a")) == 2


def test_latest_inputs_come_only_from_this_code(tmp_path, monkeypatch):
    store = Store(tmp_path / "store")
    path_a = tmp_path / "toy_code_a.py"
    mod_b = _module(tmp_path / "toy_code_b.py", SOURCE_B, monkeypatch)
    a0 = build(_stages(_module(path_a, SOURCE_A, monkeypatch), mod_b)[0], TINY, 0, store)
    a1 = build(_stages(_module(path_a, SOURCE_A.replace("K = 1", "K = 2"), monkeypatch), mod_b)[0], TINY, 0, store)
    stage_b = _stages(sys.modules["toy_code_a"], mod_b)[1]
    assert build(stage_b, TINY, 0, store).inputs == {"a": a1.id}  # the newest, and today's code built it

    path_a.write_text(SOURCE_A)  # the code is back to what built a0: a1 is passed over, and said so
    logs = []
    assert build(stage_b, TINY, 0, store, log=logs.append).inputs == {"a": a0.id}
    assert "input a: passed over 1 newer toy_a artifact(s) built by other code" in logs

    path_a.write_text(SOURCE_A.replace("K = 1", "K = 3"))  # code that built neither: refused, unless named
    with pytest.raises(ArtifactError, match=rf"toy_a: no artifact .* built by this code \(the newest, {a1.id}: "):
        build(stage_b, TINY, 0, store)
    with pytest.raises(ArtifactError, match=rf"toy_code_a changed since\); .* --input a={a1.id}"):
        build(stage_b, TINY, 0, store)
    assert build(stage_b, TINY, 0, store, {"a": a1.id[:6]}).inputs == {"a": a1.id}


def test_a_resumable_build_works_in_a_directory_of_its_own_code(tmp_path, monkeypatch):
    store = Store(tmp_path / "store")
    mod_b = _module(tmp_path / "toy_code_b.py", SOURCE_B, monkeypatch)
    dirs = []
    for k in (1, 2):
        mod_a = _module(tmp_path / "toy_code_a.py", SOURCE_A.replace("K = 1", f"K = {k}"), monkeypatch)
        art = build(_stages(mod_a, mod_b)[0], TINY, 0, store)
        dirs += mod_a.WORK_DIRS
        assert [store.work_path("toy_a", art.id)] == mod_a.WORK_DIRS and not dirs[-1].exists()  # removed when built
    assert dirs[0] != dirs[1]  # checkpoints of one code are never resumed by another


def test_print_code_shows_the_modules_the_id_covers(capsys):
    assert STATS.main(["--print-code"]) == 0
    record = json.loads(capsys.readouterr().out)["toy_stats"]
    assert record == STATS.code.record() and "stages.runner" in record["modules"]
