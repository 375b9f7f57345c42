"""`make finetune` on the tiny preset: ViPRA-FM, ViPRA-AR and Scratch-FM policies, loaded and acting."""

import json

import numpy as np
import pytest

from stages import finetune
from stages.runner import build
from stages.tokenizer import tokenize_frames
from vipra_jax import config as C
from vipra_jax.artifacts import Store
from vipra_jax.data import episode_paths, read_episode
from vipra_jax.data.token_corpus import load_tokens
from vipra_jax.loaders.policy import load_policy
from vipra_jax.loaders.tokenizer import load_tokenizer
from vipra_jax.loaders.video_model import load_pretrained
from vipra_jax.models.ar_head import BinnedHead
from vipra_jax.models.fm_head import FlowMatchingHead


@pytest.fixture(scope="module")
def demo_frames(collected):
    _, _, demos = collected
    ep = read_episode(episode_paths(demos.path / "episodes")[0])
    return np.stack([ep.frames[[0, 1]], ep.frames[[5, 6]]]), [ep.meta.instruction] * 2


@pytest.mark.slow
@pytest.mark.parametrize("head", ["fm", "ar"])
def test_finetune_learns_and_its_policy_acts(pretrained, tokenized, demo_frames, head):
    store, *_ = pretrained
    assert finetune.main(["--preset", "tiny", "--store", str(store.root), "--finetune.model.head", head]) == 0
    art = next(
        store.find(f"finetune/{p.name}")
        for p in sorted((store.root / "finetune").iterdir())
        if json.loads((p / "manifest.json").read_text())["config"]["finetune"]["model"]["head"] == head
    )
    assert art.manifest["inputs"]["pretrain"] == store.latest("pretrain").id
    rows = [json.loads(x) for x in art.file("metrics.jsonl").read_text().splitlines()]
    key = "fm" if head == "fm" else "ce/actions"
    assert rows[-1][key] < rows[0][key]  # the loss falls on tiny
    m = art.manifest["metrics"]
    assert m["init"] == "pretrained" and np.isfinite(m["val/action_mse"])
    assert ("bins.json" in art.files) == (head == "ar")
    policy = load_policy(store, art)
    assert type(policy.model) is {"fm": FlowMatchingHead, "ar": BinnedHead}[head]
    frames, instr = demo_frames
    a = policy.act(frames, instr)
    assert a.shape == (2, 14, 7) and np.isfinite(a).all()
    np.testing.assert_array_equal(policy.act(frames, instr), a)
    if head == "ar":  # bin values of the training demos: every action lies in their range
        values = np.asarray(policy.model.bins.values)
        lo, hi = values.min(1), values.max(1)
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
    assert load_policy(Store(tok.path.parent.parent), art).act(frames, instr).shape == (2, 14, 7)


@pytest.mark.slow
def test_finetune_refuses_an_unknown_input(pretrained, tokenized, capsys):
    store, *_ = pretrained
    rc = finetune.main(["--preset", "tiny", "--store", str(store.root), "--input", "tokenizer=nope"])
    assert rc == 2 and "tokenizer/nope" in capsys.readouterr().err


@pytest.mark.slow
def test_vipra_starts_from_the_pretrained_weights_and_scratch_does_not(pretrained, tokenized, collected):
    import jax
    from flax import nnx

    store, _, pre = pretrained
    _, tok, _, demo_tokens = tokenized
    _, _, demos = collected
    cfg = C.preset("tiny")
    inputs = {"pretrain": pre, "demos": demos, "demo_image_tokens": demo_tokens, "tokenizer": tok}
    model, _ = finetune._base_model(cfg, inputs, 0, ["put carrot on plate"])
    video, _ = load_pretrained(pre)
    ours = jax.tree.leaves(nnx.state(model.video, nnx.Param))
    theirs = jax.tree.leaves(nnx.state(video, nnx.Param))
    assert all(np.array_equal(np.asarray(a), np.asarray(b)) for a, b in zip(ours, theirs, strict=True))
    scratch, _ = finetune._base_model(
        cfg, {k: v for k, v in inputs.items() if k != "pretrain"}, 0, ["put carrot on plate"]
    )
    emb = np.asarray(scratch.video.image_embed.embedding[...])
    assert emb.shape == np.asarray(video.image_embed.embedding[...]).shape
    assert not np.allclose(emb, np.asarray(video.image_embed.embedding[...]))


@pytest.mark.slow
def test_finetune_trains_on_the_first_num_demos_training_demos_and_scores_the_validation_demos(
    pretrained, tokenized, collected, tmp_path, monkeypatch
):
    """Every training batch comes from the first `num_demos` training demos; the scored windows from the
    validation demos only."""
    store, _, pre = pretrained
    _, tok, _, demo_tokens = tokenized
    _, _, demos = collected
    index = json.loads(demos.file("index.json").read_text())
    train_files = [r["file"] for r in index if r["split"] == "train"]
    val_files = [r["file"] for r in index if r["split"] == "val"]
    assert (len(train_files), len(val_files)) == (4, 2)  # tiny: 4 + 2
    _, tokens = load_tokens(demo_tokens)
    assert set(tokens) == set(train_files + val_files)  # demo_image_tokens covers the validation demos too
    owner = {}  # image-token row -> the demos whose frames have it
    for name, t in tokens.items():
        for row in t:
            owner.setdefault(row.tobytes(), set()).add(name)
    batches, scored = [], []
    real_train, real_eval = finetune.train_model, finetune.evaluate

    def spy_train(model, optim, loss_fn, batch_fn, *args, **kw):
        def recorded(step):
            batches.append(batch_fn(step))
            return batches[-1]

        return real_train(model, optim, loss_fn, recorded, *args, **kw)

    def spy_eval(model, windows, *args):
        scored.append(windows)
        return real_eval(model, windows, *args)

    monkeypatch.setattr(finetune, "train_model", spy_train)
    monkeypatch.setattr(finetune, "evaluate", spy_eval)
    cfg = C.override(C.preset("tiny"), {"finetune.num_demos": 2, "finetune.run.steps": 6, "finetune.eval_windows": 8})
    inputs = {"pretrain": pre, "demos": demos, "demo_image_tokens": demo_tokens, "tokenizer": tok}
    art = build(finetune.FINETUNE, cfg, 0, Store(tmp_path), inputs)
    report = json.loads(art.file("eval.json").read_text())
    assert report["train_demos"] == train_files[:2] and report["val_demos"] == val_files
    assert art.manifest["metrics"]["demos"] == 2 and art.manifest["metrics"]["val_demos"] == 2
    assert art.manifest["metrics"]["windows"] == sum(len(tokens[f]) for f in train_files[:2])
    assert len(batches) == 6
    for obs, _ in batches:
        for row in obs.frames.reshape(-1, obs.frames.shape[-1]):
            assert owner[row.tobytes()] & set(train_files[:2]), "a training frame from outside the first 2 demos"
    (windows,) = scored
    assert windows.names == val_files and np.isfinite(report["validation"]["action_mse"])
    got = windows.gather(np.arange(len(windows))).obs
    assert len(windows) == sum(len(tokens[f]) for f in val_files)
    for row in got.frames.reshape(-1, got.frames.shape[-1]):
        assert owner[row.tobytes()] & set(val_files)


@pytest.mark.slow
def test_finetune_refuses_more_demos_than_the_artifact_has(pretrained, tokenized, collected, tmp_path):
    _, _, pre = pretrained
    _, tok, _, demo_tokens = tokenized
    _, _, demos = collected
    cfg = C.override(C.preset("tiny"), {"finetune.num_demos": 5})
    inputs = {"pretrain": pre, "demos": demos, "demo_image_tokens": demo_tokens, "tokenizer": tok}
    with pytest.raises(C.ConfigError, match=rf"finetune.num_demos: 5 .*demos/{demos.id} has 4"):
        build(finetune.FINETUNE, cfg, 0, Store(tmp_path), inputs)


@pytest.mark.slow
@pytest.mark.parametrize(
    "overrides, message",
    [
        ({"finetune.augment_frames": "together"}, r"finetune.augment_frames: 'together' needs finetune.augment true"),
        ({"finetune.augment_style": "shift"}, r"finetune.augment_style: 'shift' needs finetune.augment true"),
        ({"finetune.augment_shift_pad": 2}, r"finetune.augment_shift_pad: 2 needs finetune.augment true"),
        ({"finetune.augment_tokens": False}, r"finetune.augment_tokens: False needs finetune.augment true"),
        (
            {"finetune.augment": True, "finetune.augment_tokens": False},
            r"finetune.augment_tokens: false augments only the pixel encoder's frames, and "
            r"finetune.model.pixel_encoder is 'none'",
        ),
    ],
)
def test_finetune_refuses_augmentation_keys_that_nothing_reads(
    pretrained, tokenized, collected, tmp_path, overrides, message
):
    _, _, pre = pretrained
    _, tok, _, demo_tokens = tokenized
    _, _, demos = collected
    cfg = C.override(C.preset("tiny"), overrides)  # tiny: finetune.augment false
    inputs = {"pretrain": pre, "demos": demos, "demo_image_tokens": demo_tokens, "tokenizer": tok}
    with pytest.raises(C.ConfigError, match=message):
        build(finetune.FINETUNE, cfg, 0, Store(tmp_path), inputs)
    assert not list(Store(tmp_path).list())  # nothing built


def test_a_negative_shift_pad_is_refused_where_it_is_set():
    with pytest.raises(C.ConfigError, match=r"finetune.augment_shift_pad: -2; expected from 0 to"):
        C.override(C.preset("tiny"), {"finetune.augment": True, "finetune.augment_shift_pad": -2})


@pytest.mark.slow
@pytest.mark.parametrize(
    "overrides, chunk", [({"finetune.model.action_chunk": 1}, 1), ({"finetune.model.future_frame_loss": True}, 14)]
)
def test_the_ablation_policies_train_and_act(pretrained, tokenized, collected, tmp_path, demo_frames, overrides, chunk):
    """-AC finetunes and acts in 1-action chunks; +SP3 generates the future frame before its actions."""
    _, _, pre = pretrained
    _, tok, _, demo_tokens = tokenized
    _, _, demos = collected
    cfg = C.override(C.preset("tiny"), {"finetune.run.steps": 3, "finetune.eval_windows": 8, **overrides})
    inputs = {"pretrain": pre, "demos": demos, "demo_image_tokens": demo_tokens, "tokenizer": tok}
    art = build(finetune.FINETUNE, cfg, 0, Store(tmp_path), inputs)
    assert json.loads(art.file("action.json").read_text())["horizon"] == chunk
    assert np.isfinite(art.manifest["metrics"]["val/action_mse"])
    policy = load_policy(Store(tok.path.parent.parent), art)
    frames, instr = demo_frames
    a = policy.act(frames, instr)
    assert a.shape == (2, chunk, 7) and np.isfinite(a).all()
    if "finetune.model.future_frame_loss" in overrides:
        assert "train/ce/future" in art.manifest["metrics"]


@pytest.mark.slow
def test_augmented_finetuning_tokenises_pixels_in_the_step(pretrained, tokenized, collected, tmp_path, monkeypatch):
    """`finetune.augment`: training batches carry the frames, the tokenizer rides along frozen; eval is unchanged."""
    _, _, pre = pretrained
    _, tok, _, demo_tokens = tokenized
    _, _, demos = collected
    seen = {}
    real_train = finetune.train_model

    def spy_train(model, optim, loss_fn, batch_fn, *args, **kw):
        seen["batch"], seen["frozen"] = batch_fn(0), kw.get("frozen")
        return real_train(model, optim, loss_fn, batch_fn, *args, **kw)

    monkeypatch.setattr(finetune, "train_model", spy_train)
    cfg = C.override(C.preset("tiny"), {"finetune.run.steps": 3, "finetune.eval_windows": 8, "finetune.augment": True})
    inputs = {"pretrain": pre, "demos": demos, "demo_image_tokens": demo_tokens, "tokenizer": tok}
    art = build(finetune.FINETUNE, cfg, 0, Store(tmp_path), inputs)
    b, _ = seen["batch"]
    assert b.images.shape == (8, 2, 64, 64, 3) and b.images.dtype == np.uint8
    assert b.future_images is None and b.future is None  # only +SP3 reads (and tokenises) the future frame
    # the pixels are the windows' frames t-1, t: tokenised, they give the precomputed tokens of the same windows
    pixels = b.images.reshape(16, 64, 64, 3)
    again = tokenize_frames(load_tokenizer(tok), pixels, C.preset("tiny").tokenizer.token_batch)
    assert (again == b.frames.reshape(16, -1)).mean() > 0.98
    assert seen["frozen"] is not None  # the tokenizer's weights, passed to the step, never optimised
    assert np.isfinite(art.manifest["metrics"]["val/action_mse"])


@pytest.mark.slow
def test_a_training_seed_retrains_on_the_same_upstream_and_keeps_the_validation_draws(
    pretrained, tokenized, collected, tmp_path, monkeypatch
):
    """`finetune.train_seed`: -1 trains with the chain's seed; the chain's own value gives the same weights (another
    id: the config says so); another value other weights from the same inputs. Validation keeps the chain's seed."""
    from stages import visuomotor

    _, _, pre = pretrained
    _, tok, _, demo_tokens = tokenized
    _, _, demos = collected
    seen = {"train": [], "val": []}
    for module in (finetune, visuomotor):
        real_train, real_eval = module.train_model, module.evaluate

        def spy_train(*args, _real=real_train, **kw):
            seen["train"].append(kw["seed"])
            return _real(*args, **kw)

        def spy_eval(*args, _real=real_eval):
            seen["val"].append(args[-1])
            return _real(*args)

        monkeypatch.setattr(module, "train_model", spy_train)
        monkeypatch.setattr(module, "evaluate", spy_eval)
    store = Store(tmp_path)
    short = C.override(C.preset("tiny"), {"finetune.run.steps": 6, "finetune.visuomotor.run.steps": 6})
    inputs = {"pretrain": pre, "demos": demos, "demo_image_tokens": demo_tokens, "tokenizer": tok}
    arts = {
        k: build(finetune.FINETUNE, C.override(short, {"finetune.train_seed": k}), 0, store, inputs) for k in (-1, 0, 3)
    }
    assert seen == {"train": [0, 0, 3], "val": [0, 0, 0]}
    params = {k: a.manifest["files"]["params.npz"]["sha256"] for k, a in arts.items()}
    assert params[-1] == params[0] != params[3]
    assert len({a.id for a in arts.values()}) == 3 and {a.manifest["metrics"]["train_seed"] for a in arts.values()} == {
        0,
        3,
    }
    assert arts[3].inputs == arts[-1].inputs  # the same upstream artifacts
    vals = [json.loads(a.file("eval.json").read_text())["validation"] for a in arts.values()]
    assert vals[0] == vals[1] and vals[2]["windows"] == vals[0]["windows"]
    base = build(
        visuomotor.FINETUNE_VISUOMOTOR, C.override(short, {"finetune.train_seed": 5}), 0, store, {"demos": demos}
    )
    assert seen["train"][-1] == 5 and seen["val"][-1] == 0 and base.manifest["metrics"]["train_seed"] == 5
