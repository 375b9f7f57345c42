"""`make eval` and `make report` on the tiny store: the eval artifact's table, rows, montage and the report."""

import io
import json

import cv2
import numpy as np
import pytest

from evals import scoring
from stages import evaluate, pipeline
from stages.runner import build
from vipra_jax import config as C
from vipra_jax.config import ConfigError
from vipra_jax.envs import tasks as T


@pytest.mark.slow
def test_make_eval_writes_rows_summary_table_and_montage(evaluated):
    store, art = evaluated
    # `make eval` rebuilds nothing: the fixtures' explicit chain is the one `pipeline eval` resolves
    assert pipeline.main(["eval", "--preset", "tiny", "--store", str(store.root)]) == 0
    assert [a.id for a in store.list("eval")] == [art.id]
    cfg = C.preset("tiny").eval
    summary = json.loads(art.file("summary.json").read_text())
    rows = [json.loads(line) for line in art.file("episodes.jsonl").read_text().splitlines()]
    n = len(cfg.tasks) * cfg.episodes * cfg.seeds
    assert len(rows) == summary["episodes"] == n == 8
    assert {r["horizon"] for r in rows} == {cfg.max_steps}
    assert {r["policy_calls"] for r in rows} == {-(-cfg.max_steps // cfg.execute_steps)}  # ceil(30 / 7) = 5
    # each row's layout at reset: a grid episode's is its row of SIMPLER's grid; a held-out one's lies elsewhere
    for r in rows:
        want = np.asarray(T.GRIDS)[T.TASK_INDEX[r["task"]], r["episode"] % T.EPISODES_PER_GRID]
        got = np.array(r["source_pose"] + r["target_pose"])
        if r["variant"] == "grid":
            np.testing.assert_allclose(got, want, atol=1e-4)
        else:
            assert got.shape == (6,) and np.abs(got[:2] - want[:2]).max() > 1e-3, r
    assert summary["policy"]["head"] == "fm" and summary["policy"]["artifact"] == f"finetune/{art.inputs['policy']}"
    # the summary is exactly the aggregate of the episode rows
    task = np.array([T.TASK_INDEX[r["task"]] for r in rows])
    variant = np.array([T.VARIANTS[r["variant"]] for r in rows])
    metrics = {k: np.array([r[k] for r in rows]) for k in (*scoring.EPISODE_METRICS, *scoring.FUNNEL_METRICS)}
    layout = np.array([r["episode"] for r in rows])
    assert scoring.aggregate(task, variant, metrics, layout) == summary["table"]  # grid: clustered by layout
    assert "n_eff" in summary["table"]["grid"]["average"]["success"]
    # the funnel falls stage by stage in every row
    for r in rows:
        stages = [r[f"funnel_{k}"] for k in scoring.FUNNEL]
        assert stages == sorted(stages, reverse=True) and set(stages) <= {0.0, 1.0}, r
    assert "### funnel (grid)" in art.file("table.md").read_text()
    assert summary["policy"]["flow_steps"] == 10 and summary["policy"]["noise"] == 1.0
    assert summary["policy"]["train_steps"] == C.preset("tiny").finetune.run.steps
    assert art.manifest["metrics"]["success"] == summary["table"]["grid"]["average"]["success"]["rate"]
    assert art.manifest["metrics"]["episodes"] == n and "time/first_batch_seconds" in art.manifest["metrics"]
    table = art.file("table.md").read_text()
    assert all(name in table for name in ("StackG2Y", "Carrot2Plate", "Spoon2Cloth", "Eggplant2Bask", "AVG"))
    cap = cv2.VideoCapture(str(art.file("montage.mp4")))
    frames = int(cap.get(cv2.CAP_PROP_FRAME_COUNT))
    ok, frame = cap.read()
    cap.release()
    size = C.preset("tiny").data.image_size
    assert ok and frames == cfg.max_steps and frame.shape == (2 * 2 * size, 4 * 2 * size, 3)  # 8 tiles, 4 a row, x2
    assert frame.std() > 5  # a rendered scene, not a blank tile
    with np.load(art.file("actions.npz")) as z:
        assert z["actions"].shape == (8, cfg.max_steps, 7) and np.isfinite(z["actions"]).all()
        assert set(np.unique(z["task"])) == set(range(4))
        assert np.abs(z["actions"][:, :, :3]).max() < 0.5  # un-normalised deltas, metres per step
        # every episode is kept here (8 <= smoothness_episodes), so the summary's jerk is theirs
        assert summary["jerk"] == pytest.approx(scoring.mean_jerk(z["actions"], z["horizon"]).tolist(), rel=1e-6)


@pytest.mark.slow
def test_report_renders_table_and_smoothness_figure(evaluated):
    store, art = evaluated
    rep = build(evaluate.REPORT, C.preset("tiny"), 0, store, {"vipra_fm": art})
    assert rep.inputs == {"vipra_fm": art.id}
    md = rep.file("report.md").read_text()
    assert "| task | ViPRA-FM |" in md and md.count("| AVG |") == 3  # success and grasp blocks, the funnel
    assert "## Funnel (grid)" in md and "| AVG | ViPRA-FM |" in md
    assert f"ViPRA-FM = finetune/{art.inputs['policy']}" in md
    img = cv2.imread(str(rep.file("smoothness.png")))
    assert img is not None and img.shape[0] > 300 and img.shape[1] > 800
    report = json.loads(rep.file("report.json").read_text())
    assert report["ViPRA-FM"]["table"] == json.loads(art.file("summary.json").read_text())["table"]


def test_eval_refuses_a_policy_of_another_frame_size(evaluated):
    store, art = evaluated
    policy = store.find(f"finetune/{art.inputs['policy']}")
    cfg = C.override(C.preset("tiny"), {"data.image_size": 32})
    with pytest.raises(ConfigError, match="data.image_size: 32, but policy finetune/.* sees 64"):
        evaluate.run_eval(cfg, {"policy": policy}, 0)


def test_eval_refuses_to_execute_more_actions_than_the_policy_returns(evaluated):
    store, art = evaluated
    policy = store.find(f"finetune/{art.inputs['policy']}")
    cfg = C.override(C.preset("tiny"), {"eval.execute_steps": 15})
    with pytest.raises(ConfigError, match=r"eval.execute_steps: 15, but finetune/.* chunks of 14 actions"):
        evaluate.run_eval(cfg, {"policy": policy}, 0)


@pytest.mark.slow
def test_the_eval_time_knobs_reach_the_closed_loop(evaluated):
    """execute_steps 1/4/14 replan as often as they say; zero noise gives one trajectory whatever the seed (the grid's
    layouts are fixed), sampled noise does not; 20 Euler steps move the actions."""
    store, art = evaluated
    policy = store.find(f"finetune/{art.inputs['policy']}")
    # 14-step episodes in 14-step segments: the native loop's programs are per control step, so they are `make eval`'s
    # (the compile cache holds them) and each run steps half of tiny's 30
    tiny = C.override(C.preset("tiny"), {"eval.max_steps": 14, "eval.segment_steps": 14})
    assert tiny.physics.backend == "native"
    steps = tiny.eval.max_steps

    def run(seed=0, **keys):
        cfg = C.override(tiny, {f"eval.{k}": v for k, v in keys.items()})
        out = evaluate.run_eval(cfg, {"policy": policy}, seed)
        rows = [json.loads(line) for line in out.files["episodes.jsonl"].decode().splitlines()]
        with np.load(io.BytesIO(out.files["actions.npz"])) as z:
            return rows, z["actions"], json.loads(out.files["summary.json"])

    for execute in (1, 4, 14):
        rows, _, summary = run(execute_steps=execute)
        assert summary["execute_steps"] == execute
        assert {r["policy_calls"] for r in rows} == {-(-tiny.eval.max_steps // execute)}, execute
    _, mean0, s0 = run(0, noise=0.0)
    _, mean1, _ = run(1, noise=0.0)
    np.testing.assert_array_equal(mean0, mean1)
    assert s0["policy"]["noise"] == 0.0
    with np.load(art.file("actions.npz")) as z:  # `make eval`: sampled, seed 0 (its first 14 steps)
        sampled0 = z["actions"][:, :steps]
    _, sampled1, _ = run(1)
    assert np.abs(sampled0 - sampled1).max() > 1e-4 and np.abs(sampled0 - mean0).max() > 1e-4
    _, twenty, s20 = run(0, noise=0.0, flow_steps=20)
    assert s20["policy"]["flow_steps"] == 20 and np.abs(twenty - mean0).max() > 1e-6


def test_the_ablation_variants_change_what_the_paper_changed():
    from vipra_jax.loaders.policy import action_shape

    cfg = C.preset("tiny")
    v = {role: pipeline.variant(cfg, keys) for role, keys in pipeline.ABLATION_VARIANTS.items()}
    for role, c in v.items():  # every variant's evaluation can run its policy's chunks
        assert 1 <= c.eval.execute_steps <= action_shape(c).horizon, role
    no_ac = v["no_ac"]  # -AC: 1-step latents in pretraining, 1-step actions in finetuning and at inference
    assert (no_ac.pretrain.model.latent_chunk, action_shape(no_ac).horizon, no_ac.eval.execute_steps) == (1, 1, 1)
    sp3 = v["plus_sp3"]  # +SP3: future-frame prediction in finetuning, not in pretraining
    assert not sp3.pretrain.model.future_frame and action_shape(sp3).future_frame_loss
    assert action_shape(v["vipra"]).horizon == 14 and v["vipra"].pretrain.model.future_frame
