"""`make finetune` on the tiny preset: ViPRA-FM, ViPRA-AR and Scratch-FM policies, loaded and acting."""

import json

import numpy as np
import pytest

from stages import finetune
from stages.runner import build
from vipra_jax import config as C
from vipra_jax.artifacts import Store
from vipra_jax.data import episode_paths, read_episode

# the tests that share the session's artifact store run on one pytest-xdist worker
pytestmark = pytest.mark.xdist_group("store")


@pytest.fixture(scope="module")
def demo_frames(collected):
    _, _, demos = collected
    ep = read_episode(episode_paths(demos.path / "episodes")[0])
    return np.stack([ep.frames[[0, 1]], ep.frames[[5, 6]]]), [ep.meta.instruction] * 2


@pytest.mark.slow
@pytest.mark.parametrize("head", ["fm", "ar"])
def test_finetune_learns_and_its_policy_acts(pretrained, tokenized, demo_frames, head):
    store, *_ = pretrained
    assert finetune.main(["--preset", "tiny", "--store", str(store.root), "--finetune.head", head]) == 0
    art = next(
        store.find(f"finetune/{p.name}")
        for p in sorted((store.root / "finetune").iterdir())
        if json.loads((p / "manifest.json").read_text())["config"]["finetune"]["head"] == head
    )
    assert art.manifest["inputs"]["pretrain"] == store.latest("pretrain").id
    rows = [json.loads(x) for x in art.file("metrics.jsonl").read_text().splitlines()]
    key = "fm" if head == "fm" else "ce/actions"
    assert rows[-1][key] < rows[0][key]  # the loss falls on tiny
    m = art.manifest["metrics"]
    assert m["init"] == "pretrained" and np.isfinite(m["val/action_mse"])
    assert ("bins.json" in art.files) == (head == "ar")
    policy = finetune.load_policy(store, art)
    frames, instr = demo_frames
    a = policy.act(frames, instr)
    assert a.shape == (2, 14, 7) and np.isfinite(a).all()
    np.testing.assert_array_equal(policy.act(frames, instr), a)
    if head == "ar":  # bin values of the training demos: every action lies in their range
        lo, hi = np.asarray(policy.bins.values).min(1), np.asarray(policy.bins.values).max(1)
        z = (a - np.asarray(policy.stats.mean)) / np.asarray(policy.stats.std)
        assert (z >= lo - 1e-4).all() and (z <= hi + 1e-4).all()


@pytest.mark.slow
def test_scratch_has_no_pretrain_input_and_builds_without_one(collected, tokenized, tmp_path, demo_frames):
    _, _, demos = collected
    _, tok, _, demo_tokens = tokenized
    cfg = C.override(C.preset("tiny"), {"finetune.init": "scratch"})
    assert finetune.stage_for(cfg) is finetune.FINETUNE_SCRATCH and "pretrain" not in finetune.FINETUNE_SCRATCH.inputs
    fresh = Store(tmp_path)  # a store with no pretrain artifact at all
    art = build(
        finetune.FINETUNE_SCRATCH, cfg, 0, fresh, {"demos": demos, "demo_image_tokens": demo_tokens, "tokenizer": tok}
    )
    assert set(art.manifest["inputs"]) == {"demos", "demo_image_tokens", "tokenizer"}
    assert art.manifest["metrics"]["init"] == "scratch"
    again = build(
        finetune.FINETUNE_SCRATCH,
        cfg,
        0,
        Store(tmp_path / "b"),
        {"demos": demos, "demo_image_tokens": demo_tokens, "tokenizer": tok},
    )
    assert again.manifest["payload_digest"] == art.manifest["payload_digest"]  # bitwise reproducible
    frames, instr = demo_frames
    assert finetune.load_policy(Store(tok.path.parent.parent), art).act(frames, instr).shape == (2, 14, 7)


@pytest.mark.slow
def test_finetune_refuses_an_unknown_input(pretrained, tokenized, capsys):
    store, *_ = pretrained
    rc = finetune.main(["--preset", "tiny", "--store", str(store.root), "--input", "tokenizer=nope"])
    assert rc == 2 and "tokenizer/nope" in capsys.readouterr().err


@pytest.mark.slow
def test_vipra_starts_from_the_pretrained_weights_and_scratch_does_not(pretrained, tokenized, collected):
    import jax
    from flax import nnx

    from stages import pretrain

    store, _, pre = pretrained
    _, tok, _, demo_tokens = tokenized
    _, _, demos = collected
    cfg = C.preset("tiny")
    inputs = {"pretrain": pre, "demos": demos, "demo_image_tokens": demo_tokens, "tokenizer": tok}
    model, _ = finetune._base_model(cfg, inputs, 0, ["put carrot on plate"])
    video, _ = pretrain.load_pretrained(pre)
    ours = jax.tree.leaves(nnx.state(model.video, nnx.Param))
    theirs = jax.tree.leaves(nnx.state(video, nnx.Param))
    assert all(np.array_equal(np.asarray(a), np.asarray(b)) for a, b in zip(ours, theirs, strict=True))
    scratch, _ = finetune._base_model(
        cfg, {k: v for k, v in inputs.items() if k != "pretrain"}, 0, ["put carrot on plate"]
    )
    emb = np.asarray(scratch.video.image_embed.embedding[...])
    assert emb.shape == np.asarray(video.image_embed.embedding[...]).shape
    assert not np.allclose(emb, np.asarray(video.image_embed.embedding[...]))
