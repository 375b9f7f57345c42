"""Success against training budget: parameter snapshots kept by the shared training loop at chosen steps (exact
across a kill and resume), stored in the finetune artifact, evaluated one eval artifact per snapshot, and the
pipeline's budget table and curve."""

import json
import shutil

import jax
import numpy as np
import pytest
from flax import nnx
from lam_helpers import batch_fn, moving_squares, setup

from stages import evaluate, finetune, pipeline, pretrain
from stages.runner import build
from vipra_jax import config as C
from vipra_jax.artifacts import Store
from vipra_jax.config import ConfigError
from vipra_jax.loaders.policy import load_policy
from vipra_jax.loaders.video_model import load_pretrained
from vipra_jax.train.checkpoint import Checkpointer
from vipra_jax.train.loop import fit
from vipra_jax.train.params_io import state_to_npz
from vipra_jax.train.snapshots import Snapshots, check_snapshot_steps, snapshot_name


def test_snapshot_steps_must_increase_and_lie_below_the_run():
    assert check_snapshot_steps((10, 20), 30, "finetune") == (10, 20)
    for bad in ((20, 10), (10, 10), (0, 5), (10, 30)):
        with pytest.raises(ConfigError, match=r"finetune.run.snapshot_steps: .*strictly increasing steps in 1..29"):
            check_snapshot_steps(bad, 30, "finetune")
    with pytest.raises(ConfigError, match="snapshot_steps: 0; expected at least 1"):
        C.override(C.preset("tiny"), {"finetune.run.snapshot_steps": "0,5"})


def _npz(path):
    with np.load(path) as z:
        return {k: z[k] for k in z.files}


def test_snapshots_hold_the_weights_of_their_step_and_a_resumed_run_writes_the_same_bytes(tmp_path, capsys):
    data = moving_squares(32)
    batches = batch_fn(data, 4)
    on_device = lambda state: jax.device_put(state, jax.devices()[0])  # noqa: E731
    graphdef, state, step = setup()
    step = jax.jit(step)
    straight = Snapshots(tmp_path / "straight", (2, 5), graphdef)
    full, _ = fit(on_device(state), step, batches, 8, snapshots=straight)
    assert (
        sorted(straight.files())
        == [snapshot_name(2), snapshot_name(5)]
        == [
            "snapshots/step_00002/params.npz",
            "snapshots/step_00005/params.npz",
        ]
    )
    # the snapshot at 2 is the state of a run of 2 steps
    _, state, _ = setup()
    two, _ = fit(on_device(state), step, batches, 2)
    expected = tmp_path / "two.npz"
    expected.write_bytes(state_to_npz(nnx.state(nnx.merge(graphdef, jax.device_get(two.params), two.buffers))))
    got, want = _npz(straight.path(2)), _npz(expected)
    assert got.keys() == want.keys() and all(np.array_equal(got[k], want[k]) for k in got)
    assert any(not np.array_equal(got[k], _npz(straight.path(5))[k]) for k in got)  # training moved on

    # killed while preparing step 7 (after the checkpoint at 6 and the snapshot at 5), then resumed
    _, state, _ = setup()
    ck = Checkpointer(tmp_path / "ck", every=3)
    killed = Snapshots(tmp_path / "killed", (2, 5), graphdef)

    def dies_at_7(k):
        if k == 7:
            raise KeyboardInterrupt
        return batches(k)

    with pytest.raises(KeyboardInterrupt):
        fit(on_device(state), step, dies_at_7, 8, checkpointer=ck, snapshots=killed)
    _, fresh, _ = setup()
    resumed, _ = fit(fresh, step, batches, 8, checkpointer=ck, snapshots=killed, desc="t")
    assert "resumed t from step 6 of 8" in capsys.readouterr().err
    for s in (2, 5):
        assert killed.path(s).read_bytes() == straight.path(s).read_bytes()
    # a work directory that lost a snapshot below the resume step is refused, naming the file
    killed.path(5).unlink()
    _, fresh, _ = setup()
    with pytest.raises(RuntimeError, match=r"step_00005/params.npz: snapshot missing .* resumes at step 8"):
        fit(fresh, step, batches, 8, checkpointer=ck, snapshots=killed)
    ck.close()


SNAPSHOTS = {"finetune.run.snapshot_steps": "10,20"}


@pytest.fixture(scope="module")
def own_store(tmp_path_factory, trained, tokenized, pretrained):
    """A store of its own holding copies of the tiny chain's upstream artifacts: the snapshot runs and their evals
    must not show up in the session store, whose tests count its evaluations and take its latest artifacts."""
    _, videos, demos, lam, labels, _ = trained
    _, tok, image_tokens, demo_tokens = tokenized
    root = tmp_path_factory.mktemp("budget_store")
    for a in (videos, demos, lam, labels, tok, image_tokens, demo_tokens, pretrained[2]):
        shutil.copytree(a.path, root / a.stage / a.id)
    store = Store(root)
    store.adopt()  # a folder of copied artifacts is a store only once marked (docs/artifacts.md)
    return store


@pytest.fixture(scope="module")
def budget_policy(own_store):
    """The tiny ViPRA-FM run (30 steps) with snapshots at 10 and 20: (store, finetune artifact, cfg)."""
    store = own_store
    pre, tok, demos, demo_tokens = (store.list(s)[0] for s in ("pretrain", "tokenizer", "demos", "demo_image_tokens"))
    cfg = C.override(C.preset("tiny"), SNAPSHOTS)
    art = build(
        finetune.FINETUNE,
        cfg,
        0,
        store,
        {"pretrain": pre, "demos": demos, "demo_image_tokens": demo_tokens, "tokenizer": tok},
    )
    return store, art, cfg


def test_finetune_stores_its_snapshots_and_eval_loads_one(budget_policy, finetuned):
    store, art, _ = budget_policy
    _, plain = finetuned
    assert {snapshot_name(10), snapshot_name(20)} <= set(art.files)
    assert not any(f.startswith("snapshots/") for f in plain.files)
    # the final weights are the plain run's (snapshots only read the state), and differ from the snapshot's
    assert art.file("params.npz").read_bytes() == plain.file("params.npz").read_bytes()
    final, at10 = _npz(art.file("params.npz")), _npz(art.file(snapshot_name(10)))
    assert final.keys() == at10.keys() and any(not np.array_equal(final[k], at10[k]) for k in final)
    # the eval's knobs reach the loaded policy: zero noise is one chunk for any seed, and the snapshot acts otherwise
    mean10 = load_policy(store, art, snapshot_step=10, noise=0.0, flow_steps=3)
    assert mean10.model.flow.steps == 3 and mean10.model.flow.noise_scale == 0.0
    assert load_policy(store, art).model.flow.steps == 10  # the policy's own (finetune.val_flow_steps)
    px = mean10.image_size
    frames = np.random.default_rng(0).integers(0, 256, (2, 2, px, px, 3), dtype=np.uint8)
    text = ["put the spoon on the towel"] * 2
    a0, a1 = mean10.act(frames, text, seed=0), mean10.act(frames, text, seed=1)
    np.testing.assert_array_equal(a0, a1)
    final_mean = load_policy(store, art, noise=0.0, flow_steps=3).act(frames, text, seed=0)
    assert np.abs(final_mean - a0).max() > 1e-4
    with pytest.raises(ConfigError, match=r"eval.snapshot_step: 15, but finetune/\w+ keeps snapshots at \[10, 20\]"):
        load_policy(store, art, snapshot_step=15)


def test_each_snapshot_gets_its_own_evaluation_and_the_budget_command_plots_them(budget_policy, tmp_path):
    store, _, cfg = budget_policy
    out = tmp_path / "budget"
    evals = pipeline.budget(cfg, 0, store, ["vipra_fm"], out, log=lambda s: None)
    by_step = evals["vipra_fm"]
    assert sorted(by_step) == [10, 20, 30]
    assert len({a.id for a in by_step.values()}) == 3  # a distinct eval artifact per snapshot
    for steps, a in by_step.items():
        summary = json.loads(a.file("summary.json").read_text())
        assert summary["policy"]["train_steps"] == steps
        assert summary["policy"]["snapshot_step"] == (0 if steps == 30 else steps)
        assert a.manifest["config"]["eval"]["snapshot_step"] == summary["policy"]["snapshot_step"]
        funnel = summary["table"]["grid"]["average"]
        assert all(0.0 <= funnel[f"funnel_{k}"]["rate"] <= 1.0 for k in ("reach", "grasp", "lift", "carry"))
    md = (out / "budget.md").read_text()
    assert "| finetune steps | ViPRA-FM |" in md and "| 10 |" in md and "| 30 |" in md
    rows = json.loads((out / "budget.json").read_text())["rows"]["grid"]
    assert [r["steps"] for r in rows] == [10, 20, 30] and all(r["lo"] <= r["rate"] <= r["hi"] for r in rows)
    assert (out / "budget.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    # the final weights' evaluation is the plain pipeline's eval of this config
    assert (
        by_step[30].id == build(evaluate.EVAL, cfg, 0, store, {"policy": by_step[30].manifest["inputs"]["policy"]}).id
    )


def test_a_policy_starts_from_a_pretrain_snapshot(own_store):
    """The pretraining budget: one pretrain run with a snapshot, a finetune from it (`finetune.pretrain_step`)."""
    store = own_store
    plain, videos, labels, tok, image_tokens, demos, demo_tokens = (
        store.list(s)[0]
        for s in ("pretrain", "videos", "labels", "tokenizer", "image_tokens", "demos", "demo_image_tokens")
    )
    cfg = C.override(C.preset("tiny"), {"pretrain.run.snapshot_steps": "10"})
    pre = build(
        pretrain.PRETRAIN,
        cfg,
        0,
        store,
        {"videos": videos, "labels": labels, "image_tokens": image_tokens, "tokenizer": tok},
    )
    assert snapshot_name(10) in pre.files
    assert pre.file("params.npz").read_bytes() == plain.file("params.npz").read_bytes()  # snapshots only read
    at10, final = load_pretrained(pre, 10)[0], load_pretrained(pre)[0]
    w10, wf = (jax.tree.leaves(nnx.state(m)) for m in (at10, final))
    assert len(w10) == len(wf) and any(not np.array_equal(a, b) for a, b in zip(w10, wf, strict=True))
    with pytest.raises(ConfigError, match=r"finetune.pretrain_step: 20, but pretrain/\w+ keeps snapshots at \[10\]"):
        load_pretrained(pre, 20)
    inputs = {"pretrain": pre, "demos": demos, "demo_image_tokens": demo_tokens, "tokenizer": tok}
    from_10 = build(finetune.FINETUNE, C.override(cfg, {"finetune.pretrain_step": 10}), 0, store, inputs)
    from_final = build(finetune.FINETUNE, cfg, 0, store, inputs)
    assert from_10.id != from_final.id
    assert from_10.file("params.npz").read_bytes() != from_final.file("params.npz").read_bytes()


def test_report_and_budget_refuse_an_unknown_role_in_one_line(tmp_path, capsys):
    store, cfg = Store(tmp_path / "store"), C.preset("tiny")
    for run in (
        lambda r: pipeline.report(cfg, 0, store, roles=r),
        lambda r: pipeline.budget(cfg, 0, store, r, tmp_path),
    ):
        with pytest.raises(ConfigError, match=r"--roles: \['vipra_xx'\]; expected some of vipra_fm, vipra_ar, "):
            run(["vipra_fm", "vipra_xx"])
        with pytest.raises(ConfigError, match=r"--roles: none; expected"):
            run([])
    # the command line: `report --roles` takes a subset; a bad one is one line naming the flag, nothing built
    rc = pipeline.main(["report", "--preset", "tiny", "--store", str(tmp_path / "store"), "--roles", "scratch_fm,bad"])
    err = capsys.readouterr().err.strip().splitlines()
    assert rc != 0 and err[-1].endswith(
        "report --roles: ['bad']; expected some of " + ", ".join(pipeline.REPORT_VARIANTS)
    )
    assert not (tmp_path / "store").exists() or Store(tmp_path / "store").list() == []
