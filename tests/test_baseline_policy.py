"""The visuomotor baseline (`finetune.init visuomotor`): its model, augmentation, training stage (a falling loss,
bit-exact resume), its policy without a tokenizer, with and without proprio, and its closed-loop evaluation."""

import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from flax import nnx

from evals.closed_loop import EpisodeSpec, LoopConfig, PolicyAdapter, evaluate
from stages import evaluate as eval_stage
from stages import finetune, pipeline, visuomotor
from stages.runner import build
from vipra_jax import config as C
from vipra_jax.artifacts import Store
from vipra_jax.config import ConfigError
from vipra_jax.data import episode_paths, read_episode
from vipra_jax.data.augment import random_shift
from vipra_jax.envs import tasks as T
from vipra_jax.envs.bridge_env import BridgeEnv, EnvConfig
from vipra_jax.loaders.policy import load_policy, visuomotor_shape
from vipra_jax.models.action_norm import ActionStats
from vipra_jax.models.batch import Actions, Observation, Text
from vipra_jax.models.text import MINILM_WIDTH
from vipra_jax.models.visuomotor_head import VisuomotorHead, VisuomotorShape
from vipra_jax.policy.policy import Policy, TextRows
from vipra_jax.train.visuomotor_objective import augment_pair

# the token policies' optimiser and run set to what would show if the baseline read them (it reads its own)
TINY = C.override(C.preset("tiny"), {"finetune.init": "visuomotor", "finetune.run.steps": 3, "finetune.optim.lr": 0.5})
PROPRIO = C.override(TINY, {"finetune.visuomotor.proprio": True})


def _obs(b: int, seed: int = 0, proprio: bool = False) -> Observation:
    rng = np.random.default_rng(seed)
    text = Text(
        jnp.asarray(np.arange(16)[None].repeat(b, 0) < 6),
        features=jnp.asarray(rng.normal(size=(b, 16, MINILM_WIDTH)), jnp.float32),
    )
    images = jnp.asarray(rng.integers(0, 256, (b, 2, 32, 32, 3)), jnp.uint8)
    state = jnp.asarray(rng.normal(size=(b, 8)), jnp.float32) if proprio else None
    return Observation(text, images=images, proprio=state)


def _model(proprio_dim: int = 0) -> VisuomotorHead:
    shape = VisuomotorShape(
        image_size=32, horizon=14, action_dim=7, widths=(8, 16), keypoints=4, feature_dim=16, proprio_dim=proprio_dim
    )
    return VisuomotorHead(shape, rngs=nnx.Rngs(0))


# ------------------------------------------------------------------------------------------------ the model


def test_the_model_maps_pixels_text_and_proprio_to_chunks_of_the_configured_shape():
    model = _model()
    obs = _obs(3)
    loss, metrics = model.compute_loss(jax.random.PRNGKey(0), obs, Actions(jnp.zeros((3, 14, 7))))
    assert loss.shape == () and np.isfinite(float(loss)) and float(metrics["fm"]) == float(loss)
    keys = jax.random.split(jax.random.PRNGKey(1), 3)
    a = np.asarray(model.sample_actions(keys, obs))
    assert a.shape == (3, 14, 7) and np.isfinite(a).all()
    # one key per example: an example's chunk does not depend on the batch it is in
    one = jax.tree.map(lambda x: x[1:2], obs)
    np.testing.assert_allclose(np.asarray(model.sample_actions(keys[1:2], one))[0], a[1], atol=1e-5)
    # the chunk depends on the pixels and on the instruction
    other = obs.replace(images=obs.images[::-1])
    assert not np.allclose(np.asarray(model.sample_actions(keys, other))[0], a[0])
    other_text = obs.replace(text=obs.text.replace(features=-obs.text.features))
    assert not np.allclose(np.asarray(model.sample_actions(keys, other_text))[0], a[0])


def test_the_instruction_can_come_as_bpe_ids():
    shape = VisuomotorShape(
        image_size=32,
        horizon=14,
        action_dim=7,
        widths=(8,),
        keypoints=4,
        feature_dim=16,
        text_encoder="bpe",
        text_vocab=40,
    )
    model = VisuomotorHead(shape, rngs=nnx.Rngs(0))
    obs = _obs(2)
    ids = jnp.asarray(np.random.default_rng(0).integers(1, 40, (2, 16)), jnp.int32)
    obs = obs.replace(text=Text(obs.text.valid, ids=ids))
    a = np.asarray(model.sample_actions(jax.random.PRNGKey(0), obs))
    assert a.shape == (2, 14, 7) and np.isfinite(a).all()
    # padding positions (valid False) do not count in the pooled instruction
    padded = obs.replace(text=Text(obs.text.valid, ids=ids.at[:, 10:].set(3)))
    np.testing.assert_allclose(model.sample_actions(jax.random.PRNGKey(0), padded), a, atol=1e-6)
    with pytest.raises(ValueError, match="text_encoder bpe needs text_vocab"):
        VisuomotorShape(image_size=32, horizon=14, action_dim=7, text_encoder="bpe")


def test_proprio_is_read_only_by_a_model_built_to_read_it():
    plain, with_p = _model(), _model(proprio_dim=8)
    obs = _obs(2, proprio=True)
    keys = jax.random.split(jax.random.PRNGKey(2), 2)
    moved = obs.replace(proprio=obs.proprio + 1.0)
    np.testing.assert_array_equal(plain.sample_actions(keys, obs), plain.sample_actions(keys, moved))
    assert not np.allclose(with_p.sample_actions(keys, obs), with_p.sample_actions(keys, moved))
    with pytest.raises(ValueError, match="reads proprio, but the observation has none"):
        with_p.sample_actions(keys, obs.replace(proprio=None))
    # z-scored by the demos' statistics, which live in the weights (not optimised)
    with_p.set_proprio_stats(np.full(8, 1.0), np.full(8, 2.0))
    assert "proprio_stats" in nnx.to_pure_dict(nnx.state(with_p, nnx.Not(nnx.Param)))
    np.testing.assert_array_equal(np.asarray(with_p.proprio_stats[...])[1], np.full(8, 2.0))


def test_random_shift_moves_both_frames_of_a_sample_by_one_offset_within_the_pad():
    x = np.zeros((16, 2, 12, 12, 3), np.float32)
    x[:, :, 6, 6] = 1.0  # one bright pixel at the same place in frames t-1 and t
    out = np.asarray(augment_pair(jax.random.PRNGKey(0), jnp.asarray(x), "shift", 3))
    offsets = set()
    for i in range(len(x)):
        (y0, x0, _), (y1, x1, _) = (np.argwhere(out[i, f] == 1.0)[0] for f in (0, 1))
        assert (y0, x0) == (y1, x1) and abs(y0 - 6) <= 3 and abs(x0 - 6) <= 3
        offsets.add((int(y0), int(x0)))
    assert len(offsets) > 1  # each sample its own shift
    np.testing.assert_array_equal(random_shift(jax.random.PRNGKey(0), jnp.asarray(x[:, 0]), 0), x[:, 0])
    np.testing.assert_array_equal(augment_pair(jax.random.PRNGKey(0), jnp.asarray(x), "none", 3), x)


def test_a_shape_that_cannot_be_built_names_its_field():
    bad = C.override(TINY, {"finetune.visuomotor.groups": 3})
    with pytest.raises(ConfigError, match=r"finetune.visuomotor.groups: 3 does not divide width 8"):
        visuomotor_shape(bad, 64, 0)
    with pytest.raises(ConfigError, match="finetune.visuomotor.widths"):
        C.override(TINY, {"finetune.visuomotor.widths": "8,0"})
    assert visuomotor_shape(PROPRIO, 64, 0).proprio_dim == 8 and visuomotor_shape(TINY, 64, 0).proprio_dim == 0


def test_a_policy_has_a_tokenizer_or_an_image_size():
    model, stats = _model(), ActionStats((0.0,) * 7, (1.0,) * 7)
    with pytest.raises(ValueError, match="a tokenizer .* or an image_size"):
        Policy(model, None, stats, TextRows("minilm", 16))


def test_the_pipeline_builds_the_baseline_from_the_demos_alone_and_reports_it():
    assert finetune.stage_for(TINY) is visuomotor.FINETUNE_VISUOMOTOR
    assert visuomotor.FINETUNE_VISUOMOTOR.inputs == {"demos": "demos"}
    assert eval_stage.EVAL_VISUOMOTOR.inputs == {"policy": "finetune_visuomotor"}
    assert pipeline.REPORT_VARIANTS["baseline_fm"] == {"finetune.init": "visuomotor"}
    assert "baseline_fm" in pipeline.DEMO_ROLES and "baseline_fm" in eval_stage.REPORT.optional
    assert eval_stage.REPORT.inputs["baseline_fm"] == "eval_visuomotor"
    assert eval_stage.REPORT_COLUMNS["baseline_fm_proprio"] == "Baseline-FM+P"
    built = []

    def plan(stage, cfg, seed, store, inputs, log=None):
        built.append((stage.name, sorted(inputs)))
        return stage.name

    real = pipeline.build
    pipeline.build = plan
    try:
        chain = pipeline.build_chain(TINY, 0, None)
    finally:
        pipeline.build = real
    assert built == [("demos", []), ("finetune_visuomotor", ["demos"]), ("eval_visuomotor", ["policy"])]
    assert set(chain) == {"demos", "policy", "eval"}


# ------------------------------------------------------------------------------------------------ the stage


@pytest.fixture(scope="module")
def baseline(collected, tmp_path_factory):
    """The tiny baseline built once into a store of its own: (store, artifact)."""
    _, _, demos = collected
    store = Store(tmp_path_factory.mktemp("baseline"))
    return store, build(visuomotor.FINETUNE_VISUOMOTOR, TINY, 0, store, {"demos": demos})


@pytest.fixture(scope="module")
def first_frames(collected):
    _, _, demos = collected
    ep = read_episode(episode_paths(demos.path / "episodes")[0])
    return np.stack([ep.frames[[0, 1]], ep.frames[[5, 6]]]), [ep.meta.instruction] * 2, ep.proprio[[1, 6]]


@pytest.mark.slow
def test_the_baseline_learns_on_the_tiny_demos_and_its_policy_acts(baseline, first_frames):
    store, art = baseline
    assert set(art.manifest["inputs"]) == {"demos"}
    assert {"params.npz", "visuomotor.json", "action.json", "action_stats.json", "eval.json"} <= set(art.files)
    rows = [json.loads(x) for x in art.file("metrics.jsonl").read_text().splitlines()]
    run = TINY.finetune.visuomotor.run
    assert [r["step"] for r in rows] == list(range(run.log_every, run.steps + 1, run.log_every))  # its own run
    assert rows[-1]["fm"] < 0.6 * rows[0]["fm"]  # the flow loss falls on the 4 tiny demos
    val = json.loads(art.file("eval.json").read_text())["validation"]
    assert val["windows"] == TINY.finetune.eval_windows and np.isfinite(val["action_mse"])
    assert val["mse_vs_mean_predictor"] == pytest.approx(val["action_mse"] / val["mean_predictor_mse"])
    assert art.manifest["metrics"]["init"] == "visuomotor" and art.manifest["metrics"]["proprio"] is False
    policy = load_policy(store, art)
    assert type(policy.model) is VisuomotorHead and policy.image_size == 64 and not policy.reads_proprio
    frames, instr, _ = first_frames
    a = policy.act(frames, instr)
    assert a.shape == (2, 14, 7) and np.isfinite(a).all()
    np.testing.assert_array_equal(policy.act(frames, instr), a)  # a seed's noise, every time
    assert not np.array_equal(policy.act(frames, instr, seed=1), a)


@pytest.mark.slow
def test_a_baseline_build_stopped_after_a_checkpoint_resumes_to_the_same_payload(
    baseline, collected, tmp_path, monkeypatch, capsys
):
    _, art = baseline
    _, _, demos = collected
    store = Store(tmp_path)
    real = visuomotor.train_model

    def crash_at_step_15(model, optim, loss_fn, batch_fn, *args, **kw):
        def batches(step):
            if step == 15:  # after tiny's checkpoint at step 10
                raise KeyboardInterrupt("stopped")
            return batch_fn(step)

        return real(model, optim, loss_fn, batches, *args, **kw)

    monkeypatch.setattr(visuomotor, "train_model", crash_at_step_15)
    with pytest.raises(KeyboardInterrupt):
        build(visuomotor.FINETUNE_VISUOMOTOR, TINY, 0, store, {"demos": demos})
    assert not store.list("finetune_visuomotor")
    monkeypatch.setattr(visuomotor, "train_model", real)
    capsys.readouterr()
    resumed = build(visuomotor.FINETUNE_VISUOMOTOR, TINY, 0, store, {"demos": demos})
    assert "resumed finetune.visuomotor " in capsys.readouterr().err
    assert resumed.id == art.id and resumed.manifest["payload_digest"] == art.manifest["payload_digest"]


@pytest.mark.slow
def test_the_baseline_with_proprio_reads_it_in_the_policy_and_in_the_closed_loop(
    baseline, collected, tmp_path, first_frames
):
    _, _, demos = collected
    store = Store(tmp_path)
    art = build(visuomotor.FINETUNE_VISUOMOTOR, PROPRIO, 0, store, {"demos": demos})
    assert art.id != baseline[1].id and art.manifest["metrics"]["proprio"] is True
    policy = load_policy(store, art)
    assert policy.reads_proprio
    frames, instr, proprio = first_frames
    with pytest.raises(ValueError, match="policy: proprio: this policy reads it"):
        policy.act(frames, instr)
    a = policy.act(frames, instr, proprio=proprio)
    assert a.shape == (2, 14, 7) and not np.allclose(policy.act(frames, instr, proprio=proprio + 0.05), a)

    # one short episode of each policy through the closed loop, the proprio reaching only the one that reads it
    env = BridgeEnv(EnvConfig(image_size=64))
    spec = [EpisodeSpec(T.TASK_INDEX["carrot_on_plate"], T.GRID, 0, 0, 8)]
    loop = LoopConfig(execute=7, segment=8, record=1, backend="native")
    for p in (policy, load_policy(*baseline)):
        out = evaluate(env, PolicyAdapter(p), spec, seed=0, num_envs=1, loop=loop)
        assert out.actions.shape == (1, 8, 7) and np.isfinite(out.actions).all()
        assert int(out.policy_calls[0]) == 2  # steps 0 and 7
        assert np.abs(out.actions[0, :, :3]).max() < 0.5 and len(out.frames[0]) == 8


@pytest.mark.slow
def test_the_baseline_evaluation_stage_names_its_policy(baseline):
    store, art = baseline
    cfg = C.override(
        TINY,
        {"eval.tasks": "eggplant_in_basket", "eval.episodes": 1, "eval.max_steps": 7, "eval.num_envs": 1},
    )
    ev = build(eval_stage.EVAL_VISUOMOTOR, cfg, 0, store, {"policy": art})
    summary = json.loads(ev.file("summary.json").read_text())
    assert summary["policy"]["artifact"] == f"finetune_visuomotor/{art.id}"
    assert summary["policy"]["init"] == "visuomotor"
    assert summary["episodes"] == 1 and summary["policy_calls"] == 1
    # the report's column (the same evaluation standing in for ViPRA-FM's, which the report requires)
    payload = eval_stage.run_report(cfg, {"vipra_fm": ev, "baseline_fm": ev}, 0)
    md = payload.files["report.md"].decode()
    assert "| task | Baseline-FM | ViPRA-FM |" in md and "Baseline-FM − ViPRA-FM" in md
    # one evaluation against itself: the paired difference over its episodes is exactly 0
    assert "paired over the same 1 episodes: [+0.0, +0.0] (includes 0)" in md
    (gap,) = json.loads(payload.files["gaps.json"])
    assert (gap["a"], gap["b"], gap["points"], gap["paired"]["diff"]) == ("Baseline-FM", "ViPRA-FM", 0.0, 0.0)


def test_the_server_passes_the_request_state_to_a_policy_that_reads_proprio():
    from vipra_jax.models.text import BPETokenizer
    from vipra_jax.serving.client import PolicyClient, ServerError
    from vipra_jax.serving.server import PolicyServer, ServeConfig

    bpe = BPETokenizer.train(["put carrot on plate"], 300)
    shape = VisuomotorShape(
        image_size=32,
        horizon=14,
        action_dim=7,
        widths=(8,),
        keypoints=4,
        feature_dim=16,
        text_encoder="bpe",
        text_vocab=bpe.vocab_size,
        text_len=6,
        proprio_dim=8,
    )
    stats = ActionStats((0.0,) * 7, (1.0,) * 7)
    policy = Policy(VisuomotorHead(shape, rngs=nnx.Rngs(0)), None, stats, TextRows("bpe", 6, bpe), image_size=32)
    srv = PolicyServer(policy, {"artifact": "finetune_visuomotor/test"}, ServeConfig(batch_sizes=(1,))).start()
    try:
        frames = np.random.default_rng(0).integers(0, 256, (2, 32, 32, 3), dtype=np.uint8)
        state = np.linspace(-1, 1, 8).astype(np.float32)
        with PolicyClient(f"ws://127.0.0.1:{srv.port}") as c:
            assert "required" in c.metadata["observation"]["state"]
            reply = c.infer({"images": frames, "prompt": "put carrot on plate", "seed": 3, "state": state})
            want = policy.act(frames[None], ["put carrot on plate"], seed=3, proprio=state[None])[0]
            np.testing.assert_array_equal(reply["actions"], want)
            with pytest.raises(ServerError, match="observation.state: this policy reads proprio"):
                c.infer({"images": frames, "prompt": "put carrot on plate", "seed": 3})
    finally:
        srv.stop()
