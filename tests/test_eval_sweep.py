"""Inference knobs are the eval's (issue 40): a sweep over Euler steps reuses one finetune artifact, gives one eval
artifact per value, and the values change the actions; a policy built before the rename still loads; the server
and the offline diagnostics take the same two knobs and nothing else."""

import io
import json

import numpy as np
import pytest

from stages import pipeline
from stages.serve import check_sampling
from vipra_jax import config as C
from vipra_jax.artifacts import Artifact
from vipra_jax.config import ConfigError
from vipra_jax.loaders.policy import load_policy, recorded_flow, sampling_knobs
from vipra_jax.models.fm_head import FlowMatching


@pytest.mark.slow
def test_an_euler_step_sweep_reuses_one_finetune_and_gives_one_eval_per_value(finetuned):
    store, policy = finetuned
    runs = {}
    for steps in (2, 4):
        # zero noise: the chunk is a function of the weights and the steps alone, so the steps are what differs
        cfg = C.override(C.preset("tiny"), {"eval.flow_steps": steps, "eval.noise": 0.0})
        runs[steps] = pipeline.build_chain(cfg, 0, store, log=lambda s: None)
    assert runs[2]["policy"].id == runs[4]["policy"].id == policy.id  # no retraining
    assert runs[2]["eval"].id != runs[4]["eval"].id
    actions, summaries = {}, {}
    for steps, chain in runs.items():
        summaries[steps] = json.loads(chain["eval"].file("summary.json").read_text())
        with np.load(io.BytesIO(chain["eval"].file("actions.npz").read_bytes())) as z:
            actions[steps] = z["actions"]
        assert chain["eval"].config["eval"]["flow_steps"] == steps  # in the eval's id, not the policy's
        assert "flow_steps" not in chain["policy"].config["finetune"]
    assert summaries[2]["policy"]["flow_steps"] == 2 and summaries[4]["policy"]["flow_steps"] == 4
    assert actions[2].shape == actions[4].shape and np.abs(actions[2] - actions[4]).max() > 1e-4


def _as_before_the_rename(art: Artifact, steps: int) -> Artifact:
    """The artifact as a manifest written before `finetune.flow_steps` became the eval's would describe it."""
    ft = {k: v for k, v in art.config["finetune"].items() if k != "val_flow_steps"} | {"flow_steps": steps}
    return Artifact(art.path, {**art.manifest, "config": {**art.config, "finetune": ft}})


def test_a_policy_built_before_the_rename_loads_with_its_own_steps_as_the_default(finetuned):
    store, policy = finetuned
    assert recorded_flow(policy) == FlowMatching(1.5, 1.0, 0.001, C.preset("tiny").finetune.val_flow_steps)
    old = _as_before_the_rename(policy, 3)
    assert recorded_flow(old).steps == 3
    assert load_policy(store, old).model.flow.steps == 3  # eval.flow_steps 0: the policy's own
    chosen = load_policy(store, old, flow_steps=5, noise=0.0).model.flow
    assert (chosen.steps, chosen.noise_scale) == (5, 0.0)
    # the same weights: with the same steps, the old-manifest policy returns the new one's chunk
    frames = np.zeros((1, 2, 64, 64, 3), np.uint8)
    new_chunk = load_policy(store, policy, flow_steps=3, noise=0.0).act(frames, ["put carrot on plate"], seed=0)
    old_chunk = load_policy(store, old, noise=0.0).act(frames, ["put carrot on plate"], seed=0)
    np.testing.assert_array_equal(new_chunk, old_chunk)
    nothing = Artifact(policy.path, {**policy.manifest, "config": {"data": policy.config["data"]}})
    with pytest.raises(ConfigError, match=r"records neither finetune.val_flow_steps nor finetune.flow_steps"):
        recorded_flow(nothing)


def test_the_server_and_the_diagnostics_take_the_two_knobs_only():
    knobs, rest = sampling_knobs(["--policy", "abc", "--eval.flow_steps", "4", "--eval.noise=0"], "vipra serve")
    assert (knobs.flow_steps, knobs.noise, rest) == (4, 0.0, ["--policy", "abc"])
    defaults, _ = sampling_knobs([], "vipra serve")
    assert (defaults.flow_steps, defaults.noise) == (0, 1.0)  # the policy's own steps, sampled noise
    with pytest.raises(ConfigError, match=r"^vipra serve: --eval.episodes: expected only the inference knobs"):
        sampling_knobs(["--eval.episodes", "3"], "vipra serve")
    with pytest.raises(ConfigError, match=r"--preset: expected only"):
        sampling_knobs(["--preset", "small"], "vipra serve")
    with pytest.raises(ConfigError, match=r"eval.flow_steps: -1"):
        sampling_knobs(["--eval.flow_steps", "-1"], "vipra serve")


def test_eval_remote_refuses_a_plan_whose_knobs_are_not_the_servers():
    meta = {"flow_steps": 10, "noise": 1.0, "own_flow_steps": 10}
    check_sampling(C.EvalConfig(), meta)  # 0: the policy's own, which the server samples with
    check_sampling(C.EvalConfig(flow_steps=10), meta)
    with pytest.raises(ConfigError, match=r"the server samples with 10 Euler steps .* --eval.flow_steps 4"):
        check_sampling(C.EvalConfig(flow_steps=4), meta)
    with pytest.raises(ConfigError, match=r"noise 1.0; start it with"):
        check_sampling(C.EvalConfig(noise=0.0), meta)
    check_sampling(C.EvalConfig(flow_steps=4), {"flow_steps": None})  # AR: greedy, reads neither
