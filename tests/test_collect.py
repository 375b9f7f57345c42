"""`make data` on the tiny preset: the collect stage builds both artifacts of valid, reproducible MCAP episodes."""

import json

import numpy as np
import pytest

from stages import collect
from stages.runner import build
from vipra_jax import config as C
from vipra_jax.artifacts import Store
from vipra_jax.data import Episode, EpisodeMeta, WindowedDataset, collect_plan, read_episode


@pytest.fixture(scope="module")
def built(collected):
    return collected


@pytest.mark.slow
def test_tiny_collect_builds_videos_and_demos(built):
    _, videos, demos = built
    cfg = C.preset("tiny").collect
    index = json.loads(videos.file("index.json").read_text())
    n_videos = 4 * (cfg.video_episodes_per_task + cfg.hand_episodes_per_task) + cfg.play_episodes
    assert len(index) == n_videos == videos.metrics["episodes"]
    assert {e["embodiment"] for e in index} == {"widowx250s", "floating_hand"}
    assert sum(e["task"] == "play" for e in index) == cfg.play_episodes
    ep = read_episode(videos.file(index[0]["file"]))
    assert ep.actions is None and ep.proprio is None and ep.num_steps == cfg.max_steps
    assert ep.frames.shape[1:] == (64, 64, 3) and ep.frames.std() > 5  # real pictures, not a blank
    assert ep.meta.instruction == "put the spoon on the towel"

    demo_index = json.loads(demos.file("index.json").read_text())
    assert len(demo_index) == cfg.demo_episodes + cfg.val_demo_episodes == demos.metrics["episodes"]
    assert [e["split"] for e in demo_index] == ["train"] * 4 + ["val"] * 2 and demos.metrics["val_episodes"] == 2
    tasks = ["spoon_on_towel", "carrot_on_plate", "stack_cube", "eggplant_in_basket"]
    assert [e["task"] for e in demo_index] == tasks + tasks[:2]  # the validation demos cycle the tasks too
    demo = read_episode(demos.file(demo_index[2]["file"]))
    assert demo.actions.shape == (cfg.max_steps, 7) and demo.proprio.shape == (cfg.max_steps, 8)
    assert np.abs(demo.actions[:, :3]).max() <= 0.05 and set(np.unique(demo.actions[:, 6])) <= {-1.0, 1.0}
    # the expert approaches the cube: the TCP ends lower than it started
    assert demo.proprio[-1, 2] < demo.proprio[0, 2] - 0.05
    windows = WindowedDataset([demo], horizon=14)
    assert next(windows.batches(4, seed=0)).actions.shape == (4, 14, 7)


@pytest.mark.slow
def test_collect_is_a_cache_hit_and_reproducible(built, tmp_path):
    store, videos, demos = built
    assert collect.main(["--preset", "tiny", "--seed", "0", "--store", str(store.root)]) == 0
    assert store.latest("videos").id == videos.id and len(store.list("videos")) == 1
    # bitwise: a fresh store with the same config and seed gets the same payload hashes (only demos, for time)
    art = build(collect.DEMOS, C.preset("tiny"), 0, Store(tmp_path))
    assert art.id == demos.id and art.manifest["payload_digest"] == demos.manifest["payload_digest"]
    # the validation demos come after the training ones: without them the training demos are the same files
    no_val = build(collect.DEMOS, C.override(C.preset("tiny"), {"collect.val_demo_episodes": 0}), 0, Store(tmp_path))
    train = [e["file"] for e in json.loads(demos.file("index.json").read_text()) if e["split"] == "train"]
    assert sorted(no_val.manifest["files"]) == sorted([*train, "index.json"])
    for f in train:
        assert no_val.manifest["files"][f]["sha256"] == demos.manifest["files"][f]["sha256"]


def _fake_record(diverged: set[int]):
    """`collect.record` without physics: tiny finite episodes in plan order, the given plan indices diverged."""

    def record(cfg, episodes, seed, with_actions, desc, first=0):
        for n, p in enumerate(episodes, first):
            meta = EpisodeMeta("stack_cube", "put the green block on the yellow block", "widowx250s", 5.0, seed, False)
            steps = cfg.collect.max_steps
            frames = np.full((steps, 8, 8, 3), n % 251, np.uint8)
            actions = np.zeros((steps, 7), np.float32) if with_actions else None
            proprio = np.zeros((steps, 8), np.float32) if with_actions else None
            yield p, Episode(frames=frames, actions=actions, proprio=proprio, meta=meta), n in diverged

    return record


def test_demo_spares_are_keyed_as_a_batch_after_the_plan():
    """Spares start at the batch after the plan's last, so a replay rebuilds their resets as any other batch's."""
    from evals import replay_demos

    cfg = C.override(C.preset("tiny"), {"collect.demo_episodes": 5, "collect.val_demo_episodes": 2})
    first, spares = collect_plan.demo_spares(cfg)
    assert first == 8 and [(p.split, p.task) for p in spares] == [("train", 1), ("val", 2)]  # tasks go on in turn
    at = collect_plan.demo_plan_at(cfg)
    assert sorted(at) == [0, 1, 2, 3, 4, 5, 6, 8, 9] and at[9] == spares[1]
    resets, _ = collect_plan.world_keys(collect_plan.batch_key(collect_plan.stream_seed(0, "demos"), 8), 8)
    keys = replay_demos.reset_keys(cfg, 0, 10)
    np.testing.assert_array_equal(keys[8:10], np.asarray(resets)[:2])
    assert not np.array_equal(keys[0], keys[8])


def test_diverged_demos_are_replaced_by_spares_and_keep_their_plan_index(monkeypatch):
    """A demo whose physics diverged is dropped and its split's next spare stands in, so each split keeps its count
    (finetuning asks for exactly `collect.demo_episodes`); the kept rows name their plan index; too many fail."""
    cfg = C.override(C.preset("tiny"), {"collect.demo_episodes": 100, "collect.val_demo_episodes": 10})
    first, spares = collect_plan.demo_spares(cfg)
    assert first == 112 and [p.split for p in spares] == ["train", "train", "val"]  # 2 % of 100, of 10: 2 and 1
    monkeypatch.setattr(collect, "record", _fake_record({3, 105}))  # a training demo and a validation demo
    payload = collect.run_demos(cfg, {}, 0)
    index = json.loads(payload.files["index.json"])
    assert [r["plan_index"] for r in index] == [n for n in range(110) if n not in (3, 105)] + [112, 114]
    assert [r["file"] for r in index[:4]] == [f"episodes/demos_{i:06d}.mcap" for i in range(4)]
    assert sorted(payload.files) == sorted([r["file"] for r in index] + ["index.json"])
    assert payload.metrics["episodes"] == 110 and payload.metrics["diverged"] == 2
    assert payload.metrics["val_episodes"] == 10 and sum(r["split"] == "train" for r in index) == 100
    # the recorded content is the spare's own episode (its frames carry its plan index)
    assert payload.files[index[-1]["file"]] != payload.files[index[-2]["file"]]
    monkeypatch.setattr(collect, "record", _fake_record({3, 112}))  # the first spare diverges too: the second serves
    index = json.loads(collect.run_demos(cfg, {}, 0).files["index.json"])
    assert [r["plan_index"] for r in index][-1:] == [113] and sum(r["split"] == "train" for r in index) == 100
    monkeypatch.setattr(collect, "record", _fake_record({1, 2, 3}))  # 3 of 100 > 2 spares: the physics is unstable
    with pytest.raises(RuntimeError, match=r"collect demos: the physics diverged in 3 episodes.*\{'train': 1\}"):
        collect.run_demos(cfg, {}, 0)
    monkeypatch.setattr(collect, "record", _fake_record({0}))  # videos are not replaced: above 2 % fails
    n = len(collect_plan.plan(cfg, "videos"))
    with pytest.raises(RuntimeError, match=rf"collect videos: the physics diverged in 1 of {n} episodes"):
        collect.run_videos(cfg, {}, 0)
