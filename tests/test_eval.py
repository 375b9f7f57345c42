"""The closed-loop evaluation (`evals/closed_loop.py`) and its scoring (`evals/scoring.py`), on CPU MJX, no pixels."""

import numpy as np
import pytest

from evals import scoring
from evals.closed_loop import (
    ClosedLoop,
    EpisodeSpec,
    ExpertPolicy,
    LoopConfig,
    ReplayPolicy,
    evaluate,
    hold_still,
    plan_episodes,
    record_first,
)
from vipra_jax.envs import tasks as T
from vipra_jax.envs.bridge_env import BridgeEnv, EnvConfig


def test_plan_covers_every_task_variant_episode_and_seed():
    specs = plan_episodes(["spoon_on_towel", "eggplant_in_basket"], ["grid", "held_out"], episodes=3, repeats=2)
    assert len(specs) == 2 * 2 * 3 * 2 and len(set(specs)) == len(specs)
    assert {s.horizon for s in specs if s.task == T.TASK_INDEX["eggplant_in_basket"]} == {120}
    assert {s.horizon for s in specs if s.task == T.TASK_INDEX["spoon_on_towel"]} == {60}
    keys = {tuple(np.asarray(s.key(0)).tolist()) for s in specs}
    assert len(keys) == len(specs)  # every episode its own key
    capped = plan_episodes(["spoon_on_towel", "eggplant_in_basket"], ["grid"], 1, 1, max_steps=90)
    assert [s.horizon for s in capped] == [60, 90]
    with pytest.raises(ValueError, match="unknown task/variant.*'sideways'"):
        plan_episodes(["spoon_on_towel"], ["sideways"], 1, 1)


def test_recorded_worlds_are_spread_over_the_tasks_of_a_batch():
    tasks = ["spoon_on_towel", "carrot_on_plate", "stack_cube"]
    specs = plan_episodes(tasks, ["grid"], episodes=8, repeats=1)  # a batch runs them task by task
    order = record_first(len(specs), 3)
    assert sorted(order) == list(range(len(specs)))  # a permutation: every episode still runs once
    assert {specs[j].task for j in order[:3]} == {T.TASK_INDEX[t] for t in tasks}  # one recorded world per task
    assert record_first(5, 0) == [0, 1, 2, 3, 4] and sorted(record_first(3, 8)) == [0, 1, 2]


def test_scripted_expert_through_the_eval_loop_solves_each_task(expert_env, expert_episodes):
    specs, out = expert_episodes
    m = scoring.episode_metrics(out.steps, out.horizon)
    # the expert's known rate on the grid is >= 90 % per task (benchmarks/RESULTS.md "Scripted expert"); these four
    # layouts it solves within 60 steps, the eggplant included
    assert [s.task for s in specs] == [0, 1, 2, 3]
    assert m["success"].tolist() == [1.0] * 4
    assert m["grasp"].tolist() == [1.0] * 4 and m["consecutive_grasp"].tolist() == [1.0] * 4
    assert m["moved_correct"].tolist() == [1.0] * 4 and m["moved_wrong"].tolist() == [0.0] * 4
    assert (m["first_success_step"] > 0).all() and (m["first_success_step"] <= out.horizon).all()
    assert m["diverged"].tolist() == [0.0] * 4
    # in MJX too (check_grasp from contact forces), the expert passes every stage of the funnel
    funnel = scoring.funnel(out.steps, out.horizon)
    assert {k: v.tolist() for k, v in funnel.items()} == {k: [1.0] * 4 for k in scoring.FUNNEL_METRICS}
    assert out.policy_calls.tolist() == out.horizon.tolist() == [60] * 4  # execute 1: a call per step
    # Grasp follows the expert's gripper: false before it first closes (approach, no contact), true for the whole
    # hold (close .. the last closed step, lift and carry), false again once it has opened over the target.
    grasp, closed = out.steps["grasp"] > 0, out.actions[..., 6] < 0
    for i in range(4):
        first, last = np.flatnonzero(closed[i])[[0, -1]]
        assert not grasp[i, :first].any() and grasp[i, first + 1 : last + 1].all(), (i, grasp[i])
        assert not grasp[i, last + 2 :].any(), (i, grasp[i])
    assert out.actions.shape == (4, 60, 7) and np.abs(out.actions[..., :3]).max() <= 0.05
    assert set(np.unique(out.actions[..., 6])) <= {-1.0, 1.0}
    with pytest.raises(ValueError, match="execute_steps: 7 is not in 1..1"):
        evaluate(expert_env, ExpertPolicy(expert_env), specs, seed=0, num_envs=4, loop=LoopConfig(execute=7))


@pytest.fixture(scope="module")
def replays():
    """No-op and a fixed action sequence, with execute 7 and 14, through one compiled loop.

    A model of only the two tasks' objects, in MuJoCo C: the loop's chunking and replanning are what is tested (the
    MJX loop is the expert's, above), and MJX's step would compile for minutes on a 2-core CPU.
    """
    env = BridgeEnv(EnvConfig(image_size=32, render=False, tasks=("stack_cube", "eggplant_in_basket")))
    specs = [EpisodeSpec(T.TASK_INDEX["stack_cube"], T.GRID, 3, 0, 30), EpisodeSpec(3, T.GRID, 5, 0, 45)]
    rng = np.random.default_rng(0)
    table = np.zeros((60, 7), np.float32)
    table[:, :3] = np.cumsum(rng.normal(0, 0.004, (60, 3)), 0).clip(-0.02, 0.02)  # a smooth wander
    table[:, 6] = np.where(np.arange(60) % 20 < 10, 1.0, -1.0)  # open, close, open, ...
    # the 45-step episode takes 2 segments
    loop = ClosedLoop(env, ReplayPolicy(table, 14), segment=30, record=0, backend="native")
    run = lambda policy, execute: evaluate(  # noqa: E731
        env,
        policy,
        specs,
        seed=0,
        num_envs=2,
        loop=LoopConfig(execute=execute, segment=30, backend="native"),
        closed_loop=loop,
    )
    return table, run(hold_still(14, 60), 14), run(ReplayPolicy(table, 14), 7), run(ReplayPolicy(table, 14), 14)


def test_a_no_op_policy_scores_zero(replays):
    _, noop, _, _ = replays
    m = scoring.episode_metrics(noop.steps, noop.horizon)
    for k in ("success", "first_success", "grasp", "moved_correct", "moved_wrong"):
        assert m[k].tolist() == [0.0, 0.0], k
    assert np.all(noop.actions[:, :, :6] == 0)


def test_replanning_every_7_or_14_steps_changes_only_how_often_the_policy_is_called(replays):
    table, _, every7, every14 = replays
    assert every7.horizon.tolist() == [30, 45]
    # the executed action at step t is row t of the table: chunk slicing and replanning offsets are right
    for i, h in enumerate(every7.horizon):
        np.testing.assert_array_equal(every7.actions[i, :h], table[:h])
    np.testing.assert_array_equal(every7.actions, every14.actions)
    # proprio before each action: the episode starts at the home TCP; steps past the horizon are cut off (zeros)
    np.testing.assert_array_equal(every7.proprio, every14.proprio)
    np.testing.assert_allclose(every7.proprio[:, 0, :3], [[0.22, 0.0, 0.16]] * 2, atol=0.01)
    assert not every7.proprio[0, 30:].any()
    assert np.ptp(every7.proprio[1, :45, :3], axis=0).max() > 0.005  # the TCP follows the wander
    assert np.ptp(every7.proprio[1, :45, 7]) > 0.5  # and the fingers the open/close table (opening 0..1)
    for k in every7.steps:
        np.testing.assert_array_equal(every7.steps[k], every14.steps[k])
    assert every7.policy_calls.tolist() == [5, 7]  # ceil(30 / 7), ceil(45 / 7)
    assert every14.policy_calls.tolist() == [3, 4]
    assert np.any(every7.steps["grasp"]) or np.any(every7.actions[:, :, 2])  # the sequence does something


def test_episode_metrics_from_known_step_records():
    t = 8
    steps = {
        k: np.zeros((3, t), np.float32) for k in ("success", "src_on_target", "grasp", "moved_correct", "moved_wrong")
    }
    steps["success"][0, [3, 4]] = 1  # on target mid-episode, then knocked off: first-success only
    steps["success"][1, 5] = 1  # on target at its final step (horizon 6); later steps lie past it
    steps["success"][2, 7] = 1  # on target only past its horizon (4): does not count
    steps["grasp"][0, 1:6] = 1  # 5 in a row
    steps["grasp"][1, [0, 1, 2, 3, 5, 6]] = 1  # 4 in a row, then a gap
    steps["moved_correct"][0, 2:5] = 1  # moved, then back near its start: SIMPLER reads the final step
    steps["moved_correct"][1, 2:] = 1  # moved and stays moved
    steps["moved_wrong"][2, 1:] = 1  # past its horizon too; its final step (3) counts
    m = scoring.episode_metrics(steps, np.array([8, 6, 4]))
    assert m["success"].tolist() == [0, 1, 0]
    assert m["first_success"].tolist() == [1, 1, 0]
    assert m["first_success_step"].tolist() == [4, 6, -1]
    assert m["grasp"].tolist() == [1, 1, 0]
    assert m["consecutive_grasp"].tolist() == [1, 0, 0]
    assert m["moved_correct"].tolist() == [0, 1, 0]
    assert m["moved_wrong"].tolist() == [0, 0, 1]
    assert m["diverged"].tolist() == [0, 0, 0]  # no record: none diverged
    with pytest.raises(ValueError, match="horizon"):
        scoring.episode_metrics(steps, np.array([9, 1, 1]))
    # episode 1's physics diverged at step 2 and its world was held on the target: what it did before counts, its
    # final-step results do not
    steps["diverged"] = np.zeros((3, t), np.float32)
    steps["diverged"][1, 2:] = 1
    m = scoring.episode_metrics(steps, np.array([8, 6, 4]))
    assert m["diverged"].tolist() == [0, 1, 0]
    assert m["success"].tolist() == [0, 0, 0] and m["moved_correct"].tolist() == [0, 0, 0]
    assert m["first_success"].tolist() == [1, 1, 0] and m["grasp"].tolist() == [1, 1, 0]


def test_wilson_interval_matches_known_values():
    assert scoring.wilson(24, 24) == pytest.approx((0.8620, 1.0), abs=1e-4)
    assert scoring.wilson(0, 10) == pytest.approx((0.0, 0.2775), abs=1e-4)
    assert scoring.wilson(5, 10) == pytest.approx((0.2366, 0.7634), abs=1e-4)
    lo, hi = scoring.wilson(120, 240)
    assert lo < 0.5 < hi and hi - lo == pytest.approx(0.1255, abs=1e-3)


def test_aggregate_gives_the_known_table():
    task = np.array([0, 0, 0, 0, 3, 3, 0, 0])
    variant = np.array([0, 0, 0, 0, 0, 0, 2, 2])
    metrics = {k: np.zeros(8) for k in scoring.EPISODE_METRICS}
    metrics["success"][[0, 1, 4]] = 1  # spoon 2/4, eggplant 1/2 on the grid; held-out 0/2
    metrics["grasp"][[0, 1, 2, 4, 5, 6]] = 1
    table = scoring.aggregate(task, variant, metrics)
    assert set(table) == {"grid", "held_out"}
    grid = table["grid"]
    assert grid["spoon_on_towel"]["success"]["rate"] == 0.5 and grid["spoon_on_towel"]["success"]["n"] == 4
    assert grid["eggplant_in_basket"]["success"]["rate"] == 0.5
    assert grid["spoon_on_towel"]["grasp"]["rate"] == 0.75 and grid["eggplant_in_basket"]["grasp"]["rate"] == 1.0
    assert grid["average"]["grasp"]["rate"] == pytest.approx(0.875)  # mean of task rates, not pooled (5/6)
    assert grid["average"]["grasp"]["n"] == 6
    assert table["held_out"]["spoon_on_towel"]["success"]["k"] == 0
    assert table["held_out"]["spoon_on_towel"]["grasp"]["rate"] == 0.5


def test_mean_jerk_is_zero_for_quadratic_motion_and_positive_for_noise():
    t = np.arange(20, dtype=np.float64)
    smooth = np.stack([0.01 * t**2] * 7, -1)[None]
    assert np.allclose(scoring.mean_jerk(smooth, np.array([20])), 0)
    noisy = smooth + np.random.default_rng(0).normal(0, 0.1, smooth.shape)
    assert (scoring.mean_jerk(noisy, np.array([20])) > 0.1).all()


def _summary(rates: dict[str, float], n: int = 24) -> dict:
    """An eval summary with the given success (= grasp) rate per task, n episodes each."""
    hits = {t: round(r * n) for t, r in rates.items()}
    rows = {t: {m: scoring.rate([1] * k + [0] * (n - k)) for m in ("success", "grasp")} for t, k in hits.items()}
    pooled = [int(i < k) for k in hits.values() for i in range(n)]
    mean = float(np.mean(list(rates.values())))
    rows["average"] = {m: {**scoring.rate(pooled), "rate": mean} for m in ("success", "grasp")}
    return {"table": {"grid": rows}, "policy": {"artifact": "x/y"}}


def test_comparison_table_has_the_paper_layout_and_bolds_the_best():
    from evals import report

    a = _summary({"stack_cube": 0.5, "eggplant_in_basket": 1.0})
    b = _summary({"stack_cube": 0.25, "eggplant_in_basket": 1.0})
    md = report.comparison_table({"Scratch-FM": b, "ViPRA-FM": a})
    lines = md.splitlines()
    assert lines[0] == "| task | Scratch-FM | ViPRA-FM |"
    stack = next(line for line in lines if line.startswith("| StackG2Y"))
    assert stack == "| StackG2Y | 25.0 [12–45] | **50.0 [31–69]** |"
    egg = next(line for line in lines if line.startswith("| Eggplant2Bask"))
    assert "**" not in egg  # a tie is not bolded
    assert [line.split(" |")[0] for line in lines if line.startswith("| AVG")] == ["| AVG", "| AVG"]
    assert "no evaluation of the held_out variant" in report.comparison_table({"a": a}, "held_out")


@pytest.mark.slow
def test_a_one_step_policy_returns_chunks_of_one_and_replans_every_step():
    """-AC: `finetune.model.action_chunk 1` gives [B, 1, 7] chunks; the loop (execute 1) replans each step."""
    from flax import nnx

    from evals.closed_loop import PolicyAdapter
    from vipra_jax.loaders.policy import make_head
    from vipra_jax.models.action_norm import ActionStats
    from vipra_jax.models.fm_head import FlowMatching
    from vipra_jax.models.text import BPETokenizer
    from vipra_jax.models.transformer import TransformerShape
    from vipra_jax.models.video_action_head import ActionShape
    from vipra_jax.models.video_model import VideoModelShape
    from vipra_jax.models.vq_tokenizer import TokenizerShape, VQTokenizer
    from vipra_jax.policy.policy import Policy, TextRows

    bpe = BPETokenizer.train([t.instruction for t in T.TASKS], 300)
    video = VideoModelShape(
        TransformerShape(width=32, depth=1, heads=2, kv_heads=2, mlp_dim=64),
        "bpe",
        bpe.vocab_size,
        text_len=6,
        image_codes=16,
        image_tokens=4,
        latent_codes=8,
        codes_per_transition=4,
        latent_chunk=1,
    )
    model = make_head(video, ActionShape(action_chunk=1), rngs=nnx.Rngs(0), flow=FlowMatching(steps=2))
    tok = VQTokenizer(TokenizerShape(image_size=16, channels=8, downsample=8, levels=(4, 4)), rngs=nnx.Rngs(0))
    stats = ActionStats((0.0,) * 6 + (0.0,), (0.01,) * 6 + (1.0,))
    policy = Policy(model, tok, stats, TextRows("bpe", 6, bpe))
    frames = np.random.default_rng(0).integers(0, 256, (2, 2, 16, 16, 3), dtype=np.uint8)
    assert policy.act(frames, [T.TASKS[0].instruction] * 2).shape == (2, 1, 7)
    env = BridgeEnv(EnvConfig(image_size=16, tasks=("stack_cube",)))  # one task's objects: a smaller program
    specs = [EpisodeSpec(T.TASK_INDEX["stack_cube"], T.GRID, 0, 0, 6)]
    # MuJoCo C physics: the loop's chunking is what is tested, and MJX's step would compile for minutes here
    loop = LoopConfig(execute=1, segment=6, backend="native")
    out = evaluate(env, PolicyAdapter(policy), specs, seed=0, num_envs=1, loop=loop)
    assert out.policy_calls.tolist() == [6]  # a new 1-action chunk at every control step
    assert np.abs(np.diff(out.actions[0, :, :6], axis=0)).max() > 0  # each step's action is a fresh sample
    with pytest.raises(ValueError, match="execute_steps: 2 is not in 1..1"):
        evaluate(env, PolicyAdapter(policy), specs, seed=0, num_envs=1, loop=LoopConfig(execute=2, segment=6))
