"""What the failures are: the funnel (reach -> grasp -> lift -> carry -> success) on scripted episodes whose stages
are known, the scripted expert queried in the states a policy reaches, the eval-time sampling knobs, and intervals
that respect the grid's fixed layouts."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from flax import nnx

from evals import report as R
from evals import scoring
from evals.closed_loop import EpisodeSpec, ExpertPolicy, LoopConfig, evaluate, hold_still
from vipra_jax import config as C
from vipra_jax.envs import tasks as T
from vipra_jax.loaders.policy import inference_flow, make_head
from vipra_jax.models.fm_head import FlowMatching
from vipra_jax.models.transformer import TransformerShape
from vipra_jax.models.video_action_head import ActionShape
from vipra_jax.models.video_model import VideoModelShape

# the expert's grid episodes of tests/conftest.py (one per task), on MuJoCo C: each is solved there too
EPISODES = [EpisodeSpec(t, T.GRID, e, 0, 60) for t, e in ((0, 1), (1, 7), (2, 13), (3, 13))]


class OpenHandedExpert(ExpertPolicy):
    """The expert's motion with the gripper never closing: it reaches every object and grasps none."""

    def __call__(self, weights, obs, carry):
        action, carry = super().__call__(weights, obs, carry)
        return action.at[..., 6].set(1.0), carry


@pytest.fixture(scope="module")
def runs(expert_env):
    loop = lambda execute: LoopConfig(execute=execute, segment=60, backend="native", expert=True)  # noqa: E731
    out = {}
    for name, policy, execute in (
        ("expert", ExpertPolicy(expert_env), 1),
        ("open", OpenHandedExpert(expert_env), 1),
        ("still", hold_still(14, 1), 7),
    ):
        out[name] = evaluate(expert_env, policy, EPISODES, seed=0, num_envs=4, loop=loop(execute))
    return out


def _funnel(rollouts):
    return {k: v.tolist() for k, v in scoring.funnel(rollouts.steps, rollouts.horizon).items()}


def test_the_expert_passes_every_stage(runs):
    f = _funnel(runs["expert"])
    assert f == {k: [1.0] * 4 for k in scoring.FUNNEL_METRICS}
    steps = runs["expert"].steps
    assert (steps["reach"].sum(1) >= 10).all() and (steps["lift"].sum(1) >= 10).all()
    # lifted only while grasped
    assert not ((steps["lift"] > 0) & (steps["grasp"] == 0)).any()


def test_an_episode_that_never_closes_stops_at_reach(runs):
    f = _funnel(runs["open"])
    assert f["funnel_reach"] == [1.0] * 4
    for k in ("funnel_grasp", "funnel_lift", "funnel_carry", "funnel_success"):
        assert f[k] == [0.0] * 4, k


def test_an_episode_that_holds_still_stops_before_reach(runs):
    f = _funnel(runs["still"])
    assert f == {k: [0.0] * 4 for k in scoring.FUNNEL_METRICS}
    assert runs["still"].steps["reach"].sum() == 0


def test_the_expert_queried_in_its_own_states_agrees_with_its_actions(runs):
    agree = {
        name: scoring.expert_agreement(r.actions, r.expert_actions, r.replan, r.horizon) for name, r in runs.items()
    }
    e, still = agree["expert"], agree["still"]
    # the expert's own episodes differ from the noise-free query only by its per-episode speed and offsets
    assert (e["expert_pos_error"] < 0.01).all() and (e["expert_gripper_agreement"] >= 0.9).all()
    assert np.all(e["expert_rot_error"] < 1e-6)  # the same yaw rule in the same state
    # holding still at the start: the expert would move at its full speed (0.025 m a step) towards the object
    np.testing.assert_allclose(still["expert_pos_error"], 0.025, atol=1e-4)
    assert (still["expert_gripper_agreement"] == 1.0).all()  # both open on the way there
    # the funnel's replans of a 7-step policy: one every 7 steps within the horizon
    assert runs["still"].replan.sum(1).tolist() == [9.0] * 4


def test_funnel_stages_count_only_after_the_stage_before():
    t = 6
    z = np.zeros((3, t), np.float32)
    names = ("success", "src_on_target", "grasp", "reach", "lift", "diverged", "moved_correct", "moved_wrong")
    steps = {k: z.copy() for k in names}
    # episode 0: reach 1, grasp 2, lift 3, on target 4-5, success at the end
    steps["reach"][0, 1:] = 1
    steps["grasp"][0, 2:4] = 1
    steps["lift"][0, 3] = 1
    steps["src_on_target"][0, 4:] = steps["success"][0, 4:] = 1
    # episode 1: grasped before it was ever near (a sweep), then reaches once: the grasp does not count
    steps["grasp"][1, 0] = steps["lift"][1, 0] = 1
    steps["reach"][1, 3] = 1
    # episode 2: a push onto the target without any grasp succeeds, but the funnel stops at reach
    steps["reach"][2, 0] = 1
    steps["src_on_target"][2, 3:] = steps["success"][2, 3:] = 1
    f = scoring.funnel(steps, np.array([t, t, t]))
    assert {k: v.tolist() for k, v in f.items()} == {
        "funnel_reach": [1, 1, 1],
        "funnel_grasp": [1, 0, 0],
        "funnel_lift": [1, 0, 0],
        "funnel_carry": [1, 0, 0],
        "funnel_success": [1, 0, 0],
    }
    assert scoring.episode_metrics(steps, np.array([t, t, t]))["success"].tolist() == [1, 0, 1]


def test_the_funnel_table_shows_each_stage_per_task_and_policy():
    task = np.array([0, 0, 1, 1])
    variant = np.zeros(4, np.int64)
    base = {k: np.zeros(4) for k in scoring.EPISODE_METRICS}
    fun = {
        k: np.array(v, float)
        for k, v in zip(
            scoring.FUNNEL_METRICS, [[1, 1, 1, 0], [1, 0, 0, 0], [1, 0, 0, 0], [0, 0, 0, 0], [0, 0, 0, 0]], strict=True
        )
    }
    table = scoring.aggregate(task, variant, {**base, **fun}, layout=np.array([0, 1, 0, 1]))
    md = R.funnel_table({"P": {"table": table}}, "grid")
    assert "| Spoon2Cloth | P | 100.0 | 50.0 | 50.0 | 0.0 | 0.0 |" in md
    assert "| Carrot2Plate | P | 50.0 | 0.0 | 0.0 | 0.0 | 0.0 |" in md
    assert "| AVG | P | 75.0 | 25.0 | 25.0 | 0.0 | 0.0 |" in md


# ---------------------------------------------------------------------------------------------- intervals
def test_a_layout_deterministic_policy_gets_a_wider_interval_than_independent_draws():
    layouts = np.tile(np.arange(24), 10)  # 24 grid layouts, each repeated 10 times
    success = (layouts % 2 == 0).astype(float)  # succeeds on exactly half the layouts, every time
    clustered = scoring.clustered_rate(success, layouts)
    independent = scoring.rate(success)
    assert clustered["rate"] == independent["rate"] == 0.5 and clustered["n"] == 240
    assert clustered["hi"] - clustered["lo"] > 2.5 * (independent["hi"] - independent["lo"])
    assert clustered["lo"] < 0.5 < clustered["hi"]
    assert clustered["n_eff"] == 24.0  # the 24 layouts: the 10 repeats of each add nothing
    np.testing.assert_allclose([clustered["lo"], clustered["hi"]], scoring.wilson_p(0.5, 24.0))
    # with a fresh layout every episode (one per cluster) it is Wilson on the episodes, as before
    iid = scoring.clustered_rate(success, np.arange(240))
    assert abs(iid["n_eff"] - 240) <= 1 and abs(iid["lo"] - independent["lo"]) < 2e-3


def test_the_clustered_interval_covers_the_true_rate_of_a_layout_deterministic_policy():
    rng = np.random.default_rng(0)
    clustered = pooled = 0
    for _ in range(400):
        solvable = rng.random(24) < 0.5  # a new draw of 24 layouts; the policy solves each solvable one always
        success = np.tile(solvable, 10).astype(float)
        r = scoring.clustered_rate(success, np.tile(np.arange(24), 10))
        w = scoring.rate(success)
        clustered += r["lo"] <= 0.5 <= r["hi"]
        pooled += w["lo"] <= 0.5 <= w["hi"]
    # ~95 % coverage of the true rate (Wilson's at 24 layouts, discreteness and 400 draws: 0.92 here)
    assert clustered / 400 >= 0.9
    assert pooled / 400 < 0.7  # Wilson on the 240 episodes as if independent: far too narrow


def test_aggregate_clusters_the_grid_only_and_the_headline_weighs_variants_equally():
    n = 48
    task = np.tile(np.repeat([0, 1], 24), 3)
    variant = np.repeat([T.GRID, T.RANDOM, T.HELD_OUT], n)
    layout = np.tile(np.arange(24), 6)
    success = np.concatenate([np.tile([1.0, 0.0], 24), np.ones(n), np.zeros(n)])
    m = {k: success if k == "success" else np.zeros(3 * n) for k in scoring.EPISODE_METRICS}
    table = scoring.aggregate(task, variant, m, layout)
    assert "n_eff" in table["grid"]["average"]["success"] and "n_eff" not in table["held_out"]["average"]["success"]
    assert table["random"]["average"]["success"]["rate"] == 1.0
    h = scoring.headline(table)
    assert h["variants"] == ["random", "held_out"] and h["rate"] == 0.5 and h["n"] == 2 * n
    assert h["lo"] < 0.5 < h["hi"]
    assert scoring.headline({"grid": table["grid"]}) is None


def _rows(variant: str, success: np.ndarray, tasks=("spoon_on_towel", "stack_cube"), layouts=24, repeats=10):
    """Episode rows as `episodes.jsonl` has them: for each task, `layouts` episodes x `repeats`, in that order."""
    keys = [(t, e, r) for t in tasks for e in range(layouts) for r in range(repeats)]
    return [
        {"variant": variant, "task": t, "episode": e, "repeat": r, "success": float(v)}
        for (t, e, r), v in zip(keys, success, strict=True)
    ]


def test_the_paired_difference_removes_the_layouts_difficulty():
    rng = np.random.default_rng(0)
    easy = np.repeat(rng.random(48) < 0.5, 10)  # 2 tasks x 24 layouts: both policies solve the easy ones, always
    better = np.repeat(np.arange(48) % 8 == 0, 10)  # and a solves 6 of the hard layouts too
    a, b = easy | better, easy
    pa, pb = _rows("grid", a), _rows("grid", b)
    d = scoring.paired_difference(pa, pb, "grid")
    assert d["pairs"] == 480 and d["clusters"] == 48
    assert d["diff"] == pytest.approx(a.mean() - b.mean())
    # the same difference from the two clustered intervals side by side overlaps; the paired one excludes 0
    ra, rb = (scoring.clustered_rate(x.astype(float), np.tile(np.repeat(np.arange(24), 10), 2)) for x in (a, b))
    assert ra["lo"] < rb["hi"] and 0 < d["lo"] < d["diff"] < d["hi"]
    # by hand: per task the cluster means of the differences (1 on the layouts only a solves, else 0), s^2 / C
    per_task = [(a.astype(float) - b)[i * 240 : (i + 1) * 240 : 10] for i in range(2)]
    var = sum(x.var(ddof=1) / 24 for x in per_task) / 4
    assert d["hi"] - d["diff"] == pytest.approx(1.959964 * np.sqrt(var))
    # a policy against itself: exactly 0, no width; the order of a and b flips the sign
    assert scoring.paired_difference(pa, pa, "grid") == {
        "diff": 0.0,
        "lo": 0.0,
        "hi": 0.0,
        "pairs": 480,
        "clusters": 48,
    }
    flipped = scoring.paired_difference(pb, pa, "grid")
    assert flipped["diff"] == pytest.approx(-d["diff"]) and flipped["lo"] == pytest.approx(-d["hi"])


def test_the_paired_difference_takes_each_held_out_episode_as_its_own_cluster_and_needs_the_same_episodes():
    rng = np.random.default_rng(1)
    a, b = rng.random(480) < 0.6, rng.random(480) < 0.4
    d = scoring.paired_difference(_rows("held_out", a), _rows("held_out", b), "held_out")
    assert d["clusters"] == 480 and d["diff"] == pytest.approx(a.mean() - b.mean())
    # independent episodes: the variance of the mean difference is the per-task variance of the differences over n
    diffs = a.astype(float) - b
    var = sum(diffs[i * 240 : (i + 1) * 240].var(ddof=1) / 240 for i in range(2)) / 4
    assert d["hi"] - d["diff"] == pytest.approx(1.959964 * np.sqrt(var))
    # not paired: another variant, or other episodes (another eval config), gives None rather than a wrong number
    assert scoring.paired_difference(_rows("held_out", a), _rows("held_out", b), "grid") is None
    fewer = _rows("held_out", b[:240], tasks=("spoon_on_towel",))
    assert scoring.paired_difference(_rows("held_out", a), fewer, "held_out") is None


# ---------------------------------------------------------------------------------------------- eval-time knobs
VIDEO = VideoModelShape(
    TransformerShape(width=32, depth=2, heads=4, kv_heads=2, mlp_dim=64),
    "minilm",
    0,
    text_len=6,
    image_codes=16,
    image_tokens=9,
    latent_codes=8,
    codes_per_transition=4,
    latent_chunk=14,
)


def _sample(flow: FlowMatching, seed: int):
    from vipra_jax.models.batch import Observation

    model = make_head(VIDEO, ActionShape(), rngs=nnx.Rngs(0), flow=flow)
    r = np.random.default_rng(0)
    obs = Observation.from_dict(
        {
            "text_features": r.normal(size=(2, 6, 384)).astype(np.float32),
            "text_valid": np.ones((2, 6), bool),
            "frames": r.integers(0, 16, (2, 2, 9)).astype(np.int32),
        }
    )
    return np.asarray(model.sample_actions(jax.random.PRNGKey(seed), jax.tree.map(jnp.asarray, obs)))


def test_zero_noise_is_deterministic_across_seeds_and_sampled_noise_is_not():
    mean = [_sample(FlowMatching(noise_scale=0.0), s) for s in (0, 1)]
    np.testing.assert_array_equal(mean[0], mean[1])
    sampled = [_sample(FlowMatching(), s) for s in (0, 1)]
    assert np.abs(sampled[0] - sampled[1]).max() > 1e-2
    assert np.abs(sampled[0] - mean[0]).max() > 1e-2


def test_the_euler_step_count_changes_the_chunk():
    ten, twenty = (
        _sample(FlowMatching(noise_scale=0.0, steps=10), 0),
        _sample(FlowMatching(noise_scale=0.0, steps=20), 0),
    )
    assert ten.shape == twenty.shape == (2, 14, 7)
    assert np.abs(ten - twenty).max() > 1e-5
    one = _sample(FlowMatching(noise_scale=0.0, steps=1), 0)
    # one Euler step from x0 = 0 is the velocity at (0, t=0): further from the 20-step chunk than 10 steps are
    assert np.abs(one - twenty).mean() > np.abs(ten - twenty).mean()


def test_the_eval_choice_wins_over_the_trained_settings():
    trained = FlowMatching(beta_a=2.0, steps=7)
    assert inference_flow(trained) == trained  # 0: the policy's own steps
    assert inference_flow(trained, 20, 0.0) == FlowMatching(beta_a=2.0, steps=20, noise_scale=0.0)
    cfg = C.override(C.preset("tiny"), {"eval.flow_steps": 0, "eval.noise": 0.0, "eval.execute_steps": 14})
    assert (cfg.eval.flow_steps, cfg.eval.noise) == (0, 0.0)
    with pytest.raises(C.ConfigError, match="eval.flow_steps: -1"):
        C.override(cfg, {"eval.flow_steps": -1})
    with pytest.raises(C.ConfigError, match="eval.reach_distance: 0.0; expected greater than 0"):
        C.override(cfg, {"eval.reach_distance": 0.0})
