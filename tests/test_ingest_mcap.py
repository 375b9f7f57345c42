"""`vipra ingest mcap DIR`: episodes written with the Foxglove SDK -> a videos/demos artifact -> the stages' readers."""

import json

import numpy as np
import pytest
from episodes import make_episode
from test_foxglove_mcap import write_with_foxglove_sdk

from stages import cli, latent
from stages.ingest import ingest_lerobot, ingest_mcap
from vipra_jax import config as C
from vipra_jax.artifacts import Store
from vipra_jax.data import Episode, EpisodeMeta, episode_paths, read_episode, write_episode
from vipra_jax.data.demos import demo_files
from vipra_jax.data.ingest import fingerprint
from vipra_jax.data.video_io import IngestError

SIZE, STEPS = 32, 16
CFG = C.override(C.preset("tiny"), {"data.image_size": SIZE, "ingest.min_steps": 10})
TASKS = ["stack_cube", "carrot_on_plate", "eggplant_in_basket"]


@pytest.fixture(scope="module")
def folder(tmp_path_factory):
    """Three demos written by the Foxglove SDK (JSON and protobuf images), one damaged file, a README."""
    root = tmp_path_factory.mktemp("mcaps")
    eps = []
    for i, (task, image) in enumerate(zip(TASKS, ["json", "protobuf", "raw"], strict=True)):
        e = make_episode(STEPS, SIZE, seed=10 + i, task=task)
        meta = EpisodeMeta(task, f"instruction {i}", "widowx250s", 5.0, i, i != 1, "3rd_view")
        ep = Episode(e.frames, e.actions, e.proprio, meta)
        (root / "robot_a").mkdir(exist_ok=True)
        write_with_foxglove_sdk(root / "robot_a" / f"ep_{i}.mcap", ep, image)
        eps.append(ep)
    good = (root / "robot_a" / "ep_0.mcap").read_bytes()
    (root / "broken.mcap").write_bytes(good[: len(good) // 2])  # an interrupted recording
    (root / "README.txt").write_text("three episodes")
    return root, eps


def test_foxglove_episodes_ingest_as_demos_exactly_with_lerobot_provenance(tmp_path, folder, capsys):
    root, eps = folder
    store = tmp_path / "store"
    argv = ["ingest", "mcap", str(root), "--kind", "demos", "--store", str(store), "--preset", "tiny"]
    assert cli.main([*argv, "--data.image_size", str(SIZE), "--ingest.min_steps", "10"]) == 0
    (art,) = Store(store).list("demos")
    src = art.config["source"]
    assert src == {"format": "mcap", "path": str(root.resolve()), "fingerprint": fingerprint(root), "files": 4}
    assert art.metrics["episodes"] == 3 and art.metrics["skipped"] == 1
    assert "broken.mcap: truncated MCAP file" in art.metrics["skipped_reasons"][0]
    index = json.loads(art.file("index.json").read_text())
    assert [r["source"] for r in index] == [f"robot_a/ep_{i}.mcap" for i in range(3)]
    for ep, path in zip(eps, episode_paths(art.path / "episodes"), strict=True):
        back = read_episode(path)  # same rate and size: every frame, action and state as the SDK wrote it
        np.testing.assert_array_equal(back.frames, ep.frames)
        np.testing.assert_array_equal(back.actions, ep.actions)
        np.testing.assert_array_equal(back.proprio, ep.proprio)
        assert (back.meta.task, back.meta.instruction, back.meta.success) == (
            ep.meta.task,
            ep.meta.instruction,
            ep.meta.success,
        )
    # finetune's reader takes them as training demos (ingested demos have no validation split)
    train, val = demo_files(Store(store).load("demos", art.id), 0)
    assert train == [r["file"] for r in index] and val == []
    # the same folder again: a cache hit
    assert ingest_mcap(root, "demos", CFG, Store(store), log=lambda s: None).id == art.id


def test_ingested_videos_feed_the_latent_stage_reader(tmp_path, folder):
    root, eps = folder
    art = ingest_mcap(root, "videos", CFG, Store(tmp_path / "s"), log=lambda s: None)
    assert art.stage == "videos" and all(read_episode(p).actions is None for p in episode_paths(art.path / "episodes"))
    data, heldout, sources = latent.corpus(CFG, {"videos": art})  # what the latent stage trains on
    assert sources[0]["artifact"] == art.id and sources[0]["episodes"] + sources[0]["heldout_episodes"] == 3
    c = CFG.latent
    first = data.clip(0)  # the training split's first clip: episode 0's first frames, exactly the SDK's pixels
    assert first.shape == (c.frames, SIZE, SIZE, 3)
    np.testing.assert_array_equal(first, eps[0].frames[: (c.frames - 1) * c.frame_stride + 1 : c.frame_stride])


def test_resampled_and_resized_like_any_source(tmp_path, folder):
    root, eps = folder
    cfg = C.override(CFG, {"data.image_size": 16, "ingest.min_steps": 5})
    art = ingest_mcap(root, "demos", cfg, Store(tmp_path / "s"), log=lambda s: None)
    back = read_episode(episode_paths(art.path / "episodes")[0])
    assert back.image_hw == (16, 16) and back.num_steps == STEPS


def test_bad_folders_and_demos_without_actions_are_one_line(tmp_path, folder, capsys):
    store = str(tmp_path / "s")
    assert cli.main(["ingest", "mcap", str(tmp_path / "nope"), "--store", store]) == 2
    assert capsys.readouterr().err.strip() == (
        f"error: {tmp_path / 'nope'}: no such directory; expected a directory of MCAP episode files (*.mcap)"
    )
    (tmp_path / "empty").mkdir()
    assert cli.main(["ingest", "mcap", str(tmp_path / "empty"), "--store", store]) == 2
    assert capsys.readouterr().err.strip() == f"error: {tmp_path / 'empty'}: no episode files (*.mcap) in it"
    vids = tmp_path / "vids"
    vids.mkdir()
    write_episode(vids / "v.mcap", make_episode(STEPS, SIZE, seed=0, actions=False, proprio_dim=0))  # actionless
    with pytest.raises(IngestError, match=r"v\.mcap: a demo needs actions"):
        ingest_mcap(vids, "demos", C.override(CFG, {"ingest.on_error": "refuse"}), Store(store), log=lambda s: None)
    assert not Store(store).list()  # nothing half-written


def test_lerobot_ingest_records_the_same_provenance_fields(tmp_path):
    from lerobot_fixtures import write_v30

    art = ingest_lerobot(write_v30(tmp_path / "ds"), "videos", CFG, Store(tmp_path / "s"), log=lambda s: None)
    assert {"format", "path", "fingerprint"} <= set(art.config["source"])
