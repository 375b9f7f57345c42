"""`evals.replay_demos`: the demos' recorded actions, replayed through the closed loop, reproduce their episodes."""

import json
from pathlib import Path

import numpy as np
import pytest

from evals import replay_demos as R
from stages import collect
from stages.runner import build
from vipra_jax import config as C
from vipra_jax.artifacts import Artifact, Store
from vipra_jax.data import collect_plan

# 4 demos, 2 worlds a batch (demos 2 and 3 come from the second batch's key); 45 steps let the expert stack the
# cube (its first success comes at about step 40), the carrot needs longer: recorded failures must replay too
DEMOS = {
    "physics.backend": "mjx",  # the MJX programs' replay (the tiny preset's own physics is MuJoCo C: the last test)
    "collect.tasks": "stack_cube,carrot_on_plate",
    "collect.demo_episodes": 3,
    "collect.val_demo_episodes": 1,
    "collect.num_envs": 2,
    "collect.max_steps": 45,
}


@pytest.fixture(scope="module")
def demos(tmp_path_factory):
    return build(collect.DEMOS, C.override(C.preset("tiny"), DEMOS), 0, Store(tmp_path_factory.mktemp("store")))


@pytest.fixture(scope="module")
def replays(demos):
    """The recorded actions, and the same with the gripper sign flipped, through one compiled loop of 4 worlds."""

    def flip(a):
        a[:, 6] = -a[:, 6]
        return a

    return R.replay(demos, num_envs=4), R.replay(demos, num_envs=4, execute=14, convert=flip)


@pytest.mark.slow
def test_replayed_demos_reproduce_their_recorded_episodes(demos, replays):
    result, _ = replays
    rows = result["demos"]
    index = json.loads(demos.file("index.json").read_text())
    assert [r["file"] for r in rows] == [e["file"] for e in index]
    assert [r["task"] for r in rows] == ["stack_cube", "carrot_on_plate", "stack_cube", "stack_cube"]
    assert [r["split"] for r in rows] == ["train", "train", "train", "val"]
    recorded = [r["recorded_success"] for r in rows]
    assert recorded == [e["success"] for e in index]
    assert any(recorded) and not recorded[1]  # successes to reproduce, and the 45-step carrot's failure
    for r in rows:
        # the reset was rebuilt from collect's key stream: the first frame is the recorded one, bit for bit
        assert r["reset_frame_equal"] and r["reset_frame_max_diff"] == 0, r["file"]
        assert r["executed_equals_table"], r["file"]  # chunks of 14 executed 7 at a time: row t at step t
        assert r["success"] == r["recorded_success"] and r["agree"], r["file"]
        # the same actions from the same state, in another compiled program: the same motion
        assert r["tcp_max_deviation_mm"] < 1.0, r
    assert all(r["grasp"] and 0 < r["first_success_step"] <= 45 for r in rows if r["recorded_success"])
    tasks = result["tasks"]
    stack = [r["recorded_success"] for r in rows if r["task"] == "stack_cube"]
    assert tasks["stack_cube"]["demos"] == 3 and tasks["stack_cube"]["success"] == pytest.approx(np.mean(stack))
    assert tasks["carrot_on_plate"]["success"] == tasks["carrot_on_plate"]["recorded_success"] == 0.0
    assert tasks["all"]["agreement"] == 1.0 and tasks["all"]["reset_frames_equal"] == 4
    ok, line = R.verdict(result)
    assert ok and line.startswith("ok: 4/4")
    assert "| carrot_on_plate | 1 | 0 % | 0 % |" in R.table(result)


@pytest.mark.slow
def test_a_flipped_gripper_sign_is_detected(replays):
    _, flipped = replays
    rows = flipped["demos"]
    assert all(r["reset_frame_equal"] and r["executed_equals_table"] for r in rows)  # still the same resets
    assert [r["success"] for r in rows] == [False] * 4 and flipped["tasks"]["all"]["success"] == 0.0
    assert not any(r["first_success"] for r in rows), rows  # never on the target, not even for a step
    failed = sum(not r["recorded_success"] for r in rows)  # these agree anyway
    ok, line = R.verdict(flipped)
    assert not ok and line.startswith("OUTCOME MISMATCH") and f"({failed}/4 demos agree)" in line


def test_reset_keys_follow_collects_batches():
    cfg = C.override(C.preset("tiny"), DEMOS)
    keys = R.reset_keys(cfg, 0, 3)
    stream = collect_plan.stream_seed(0, "demos")
    first, _ = collect_plan.world_keys(collect_plan.batch_key(stream, 0), 2)
    second, _ = collect_plan.world_keys(collect_plan.batch_key(stream, 2), 2)
    np.testing.assert_array_equal(keys, np.concatenate([np.asarray(first), np.asarray(second)[:1]]))
    assert keys.shape == (3, 2) and len({tuple(k) for k in keys.tolist()}) == 3
    # videos and demos of one stage seed draw different streams
    assert collect_plan.stream_seed(0, "videos") != stream == collect_plan.stream_seed(0, "demos")


@pytest.mark.slow
def test_replay_table_holds_still_after_the_demo(demos):
    _, loaded = R.load_demos(demos, max_demos=3)
    assert [d.index for d in loaded] == [0, 1, 2]
    # two demos of one task start from different pictures: a reset frame equal to the recorded one is that demo's
    assert not np.array_equal(loaded[0].episode.frames[0], loaded[2].episode.frames[0])
    assert loaded[0].reset_key != loaded[2].reset_key
    table = R.replay_table(loaded[:2], [45, 60])
    assert table.shape == (2, 60, 7)
    np.testing.assert_array_equal(table[1, :45], loaded[1].episode.actions)
    np.testing.assert_array_equal(table[1, 45:, :6], 0.0)  # zero deltas past the end ...
    assert set(table[1, 45:, 6].tolist()) == {float(loaded[1].episode.actions[-1, 6])}  # ... the last gripper command
    np.testing.assert_array_equal(table[0, :45], loaded[0].episode.actions)


@pytest.mark.slow
def test_a_dropped_demo_leaves_the_others_their_own_resets(demos, tmp_path):
    """`collect` leaves a diverged episode out: the rows after it keep their plan's task and reset key."""
    index = json.loads(demos.file("index.json").read_text())
    assert [r["plan_index"] for r in index] == [0, 1, 2, 3]
    for f in demos.files:
        (tmp_path / f).parent.mkdir(parents=True, exist_ok=True)
        (tmp_path / f).write_bytes(demos.file(f).read_bytes())
    (tmp_path / "index.json").write_text(json.dumps([index[0], *index[2:]]))  # plan index 1 dropped
    _, loaded = R.load_demos(Artifact(tmp_path, demos.manifest))
    keys = R.reset_keys(C.override(C.preset("tiny"), DEMOS), demos.seed, 4)
    assert [d.file for d in loaded] == [index[i]["file"] for i in (0, 2, 3)]
    assert [d.reset_key for d in loaded] == [tuple(int(k) for k in keys[i]) for i in (0, 2, 3)]
    assert [d.task for d in loaded] == [2, 2, 2]  # stack_cube: the plan's tasks at 0, 2 and 3
    (tmp_path / "index.json").write_text(json.dumps([index[2], index[0]]))  # out of plan order
    with pytest.raises(R.ReplayError, match="do not map in order onto the 4 demos"):
        R.load_demos(Artifact(tmp_path, demos.manifest))


def test_only_collected_demos_can_be_replayed(tmp_path):
    ingested = Artifact(Path(tmp_path), {"id": "abc", "stage": "demos", "config": {"data": {}, "ingest": {}}})
    with pytest.raises(R.ReplayError, match="demos/abc: config has no 'collect' section"):
        R.collect_config(ingested)
    videos = Artifact(Path(tmp_path), {"id": "abd", "stage": "videos", "config": {"data": {}, "collect": {}}})
    with pytest.raises(R.ReplayError, match="expected a demos artifact"):
        R.collect_config(videos)
    assert R.main(["--store", str(tmp_path)]) == 2  # an empty store: one error line, no traceback
    assert R.main(["--store", str(tmp_path), "--demos", "demos/0123"]) == 2


def test_jpeg_frames_are_compared_as_stored():
    frame = np.random.default_rng(0).integers(0, 256, (16, 16, 3), dtype=np.uint8)
    assert R.as_stored(frame, "png", 90) is frame
    stored = R.as_stored(frame, "jpeg", 90)
    assert stored.shape == frame.shape and stored.dtype == np.uint8 and not np.array_equal(stored, frame)
    np.testing.assert_array_equal(R.as_stored(frame, "jpeg", 90), stored)  # deterministic: compared exactly


@pytest.mark.slow
def test_demos_recorded_in_native_physics_replay_in_native_physics(tmp_path):
    """Demos collected with `physics.backend native` are replayed in MuJoCo C too (the backend they name), from the
    same resets: the recorded frames, actions and TCP path come back exactly, and so do the outcomes."""
    # the module fixture's demo counts: 4 demos in 4 worlds, so the MJX replay below runs the fixture's loop (one
    # compiled program, `replay_demos._replay_loop` keeps it) instead of compiling its own; collected in one batch of
    # the tiny preset's 8 worlds, so collect's native programs are those of the session's tiny collect (the compile
    # cache holds them) and the replay's 4 worlds are another batch size
    tiny_worlds = C.preset("tiny").collect.num_envs
    cfg = C.override(C.preset("tiny"), {**DEMOS, "physics.backend": "native", "collect.num_envs": tiny_worlds})
    assert tiny_worlds not in (4, DEMOS["collect.num_envs"])
    demos = build(collect.DEMOS, cfg, 0, Store(tmp_path / "store"))
    result = R.replay(demos, num_envs=4)
    assert result["backend"] == "native"
    rows = result["demos"]
    assert [r["task"] for r in rows] == ["stack_cube", "carrot_on_plate", "stack_cube", "stack_cube"]
    assert any(r["recorded_success"] for r in rows)
    for r in rows:
        assert r["reset_frame_equal"] and r["executed_equals_table"] and r["agree"], r
        # the same C physics in another batch size (4 worlds, collect ran 8): the motion repeats to well under a
        # micrometre; the ray caster's batched matmuls may round one channel of an edge pixel by one level
        assert r["tcp_max_deviation_mm"] < 1e-3 and r["frame_max_diff"] <= 2, r
    assert R.verdict(result)[0]
    # the same demos in MJX: reset from the same layouts, the outcomes within the backends' stated tolerance
    mjx = R.replay(demos, num_envs=4, backend="mjx")
    assert mjx["backend"] == "mjx" and all(r["reset_frame_equal"] for r in mjx["demos"])
    assert max(r["tcp_max_deviation_mm"] for r in mjx["demos"]) < 5.0
