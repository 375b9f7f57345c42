"""LAOM-style action supervision of the LAM (`latent.action_weight`, the latent stage's optional `demos` input) and
the frame stride's labelling (docs/latent_actions.md, "A little action supervision")."""

import json
import types

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from episodes import make_episode
from flax import nnx
from lerobot_fixtures import write_v21

from evals.lam_controlled import bench_config, square_clips, train_lam
from stages import latent
from stages.ingest import ingest_lerobot
from stages.runner import build
from vipra_jax import config as C
from vipra_jax.artifacts import Store
from vipra_jax.config import ConfigError
from vipra_jax.data.clips import gap_actions
from vipra_jax.data.mcap_io import write_episodes
from vipra_jax.loaders.lam import load_lam
from vipra_jax.models.lam_action_head import ActionHead, ActionHeadShape, SupervisedLAM
from vipra_jax.train.params_io import load_npz_model

_MOVES = {0: (0, 0), 1: (-1, 0), 2: (1, 0), 3: (0, -1), 4: (0, 1)}  # evals.lam_controlled's (dy, dx) per label


def _square_actions(labels, t1):
    """[N, T-1, 2] per-transition (dy, dx) of the controlled squares: the 'actions' the clips were made with."""
    a = np.array([_MOVES[int(x)] for x in labels], np.float32)
    return np.repeat(a[:, None], t1, 1)


def test_gap_actions_sum_the_deltas_and_keep_the_last_gripper_command():
    acts = np.arange(30, dtype=np.float32).reshape(10, 3)  # dims: dx, dy, gripper
    out = gap_actions(acts, np.array([0, 4]), 3)
    np.testing.assert_array_equal(out[:, :2], [[0 + 3 + 6, 1 + 4 + 7], [12 + 15 + 18, 13 + 16 + 19]])
    np.testing.assert_array_equal(out[:, 2], [8, 20])  # the gripper where it is after the gap: step t+k-1's
    np.testing.assert_array_equal(gap_actions(acts, np.array([5]), 1), acts[5:6])


def test_the_action_loss_falls_and_the_head_predicts_the_motion():
    cfg = bench_config(
        "tiny", 32, 120, {"latent.action_weight": 1.0, "latent.action_batch_size": 8, "latent.pixel_loss": "berhu"}
    )
    clips, labels = square_clips(96, 4, 32, 0)
    actions = _square_actions(labels, 3)
    model0, _ = train_lam(C.override(cfg, {"latent.run.steps": 1}), clips, 0, (clips, actions))
    model, last = train_lam(cfg, clips, 0, (clips, actions))
    assert isinstance(model, SupervisedLAM)
    held, held_labels = square_clips(64, 4, 32, 1)
    target = _square_actions(held_labels, 3).reshape(-1, 2)

    def predict(m):
        return np.asarray(jax.jit(lambda m, x: m.head(m.lam.encode(x)))(m, jnp.asarray(held, jnp.float32) / 255))

    before = ((predict(model0).reshape(-1, 2) - target) ** 2).mean()
    pred = predict(model).reshape(-1, 2)
    after = ((pred - target) ** 2).mean()
    assert after < 0.5 * before and last["action_loss"] < 0.5 * before
    r = [np.corrcoef(pred[:, d], target[:, d])[0, 1] for d in range(2)]
    assert min(r) > 0.6, r  # the held-out clips' motion, from the continuous latent


def test_weight_without_demos_and_demos_without_weight_are_one_line_errors():
    cfg = C.override(C.preset("tiny"), {"latent.action_weight": 0.5})
    with pytest.raises(ConfigError, match=r"^latent.action_weight: 0.5 needs labelled clips: --input demos=ID"):
        latent.labelled_demos(cfg, {}, 0)
    with pytest.raises(ConfigError, match=r"^--input demos: given, but latent.action_weight is 0"):
        latent.labelled_demos(C.preset("tiny"), {"demos": object()}, 0)
    with pytest.raises(ConfigError, match=r"latent.action_demos: 0.0; expected a fraction in \(0, 1\]"):
        C.override(C.preset("tiny"), {"latent.action_demos": 0.0})


def test_the_supervision_keys_stay_out_of_the_id_while_the_weight_is_0():
    base = latent.LATENT.config_of(C.preset("cpu"))
    off = latent.LATENT.config_of(C.override(C.preset("cpu"), {"latent.action_demos": 0.1, "latent.action_hidden": 8}))
    on = latent.LATENT.config_of(C.override(C.preset("cpu"), {"latent.action_weight": 1.0}))
    assert off == base and not any(k.startswith("action_") for k in base["latent"])
    assert on["latent"]["action_weight"] == 1.0 and on["latent"]["action_demos"] == 1.0


def test_labelling_at_a_frame_stride_reads_gap_k_windows():
    w = latent.label_windows(30, 14, stride=3)
    assert list(w[5, :4]) == [2, 5, 8, 11] and w[5, -1] == 29  # [t-k, t, t+k ..] clamped to the episode
    np.testing.assert_array_equal(latent.label_windows(20, 14, 1), latent.label_windows(20, 14))
    # the batched labeller's frame spans hold every window at a stride too
    eps = [make_episode(num_steps=n, size=16, seed=i) for i, n in enumerate((9, 23, 5))]
    flat = np.concatenate([ep.frames for ep in eps])
    offsets = np.cumsum([0] + [ep.num_steps for ep in eps])[:-1]
    want = np.concatenate([o + latent.label_windows(ep.num_steps, 4, 3) for o, ep in zip(offsets, eps, strict=True)])
    got = []
    for frames, idx, valid in latent._window_batches(iter(eps), 4, 6, 3):
        got.append(frames[idx[:valid]])
    np.testing.assert_array_equal(np.concatenate(got), flat[want])


def test_mean_correlation_is_defined_for_constant_predictions_and_targets():
    t = np.stack([np.arange(6.0), np.full(6, -4000.0005), np.array([1.0, -1, 1, -1, 1, -1])], 1)
    pred = np.stack([2 * np.arange(6.0) + 3, np.arange(6.0), np.full(6, 0.25)], 1)
    # dim 0: r = 1; dim 1: the target is constant, left out; dim 2: a constant prediction, r = 0 (not 0/0)
    assert latent.mean_correlation(pred, t) == pytest.approx(0.5)
    assert latent.mean_correlation(-pred[:, :1], t[:, :1]) == pytest.approx(-1.0)
    assert latent.mean_correlation(pred, np.ones_like(t)) == 0.0


def _demos(tmp_path, episodes):
    write_episodes(tmp_path / "episodes", episodes)
    return types.SimpleNamespace(path=tmp_path)


def test_labelled_demos_score_only_varying_dims_and_refuse_constant_actions(tmp_path):
    cfg = C.override(C.preset("tiny"), {"data.image_size": 16, "latent.action_weight": 1.0, "latent.holdout_every": 2})
    eps = [make_episode(num_steps=n, size=16, seed=i) for i, n in enumerate((12, 3, 12, 12))]
    for ep in eps:
        ep.actions[:, 3] = 0.5  # a joint never commanded
    lab = latent.labelled_demos(cfg, {"demos": _demos(tmp_path / "a", eps)}, 0)
    assert lab["episodes"] == [0, 2] and lab["of"] == 2 and lab["varying_dims"] == [0, 1, 2, 4, 5, 6]
    assert lab["held"] is not None and lab["held"].num_episodes == 1  # episode 1 (3 steps) holds no clip
    short = [eps[0], eps[1]]  # the only held-out episode is too short for a clip: no held-out score, no error
    assert latent.labelled_demos(cfg, {"demos": _demos(tmp_path / "b", short)}, 0)["held"] is None
    still = [make_episode(num_steps=12, size=16, seed=i) for i in range(2)]
    for ep in still:
        ep.actions[:] = 0.1
    same = r"^--input demos: the actions of labelled episodes \[0\] are constant \(std <= 1e-06\) in all 7 dim"
    with pytest.raises(ConfigError, match=same + r"ensions: nothing for latent.action_weight to supervise$"):
        latent.labelled_demos(cfg, {"demos": _demos(tmp_path / "c", still)}, 0)
    with pytest.raises(ConfigError, match=r"^--input demos: labelled episodes \[0\]: clips: no episode has the"):
        latent.labelled_demos(cfg, {"demos": _demos(tmp_path / "d", [eps[1], eps[1]])}, 0)


def _payload(art):
    """The artifact's files but the manifest and its checksum (they record the build's time and duration)."""
    files = {p.relative_to(art.path).as_posix(): p.read_bytes() for p in sorted(art.path.rglob("*")) if p.is_file()}
    return {k: v for k, v in files.items() if k not in ("manifest.json", "manifest.sha256")}


@pytest.mark.slow
def test_the_latent_stage_with_demos_records_the_supervision(tmp_path):
    store = Store(tmp_path / "store")
    cfg = C.override(
        C.preset("tiny"), {"latent.action_weight": 1.0, "latent.action_demos": 1.0, "latent.holdout_every": 2}
    )
    videos = ingest_lerobot(write_v21(tmp_path / "v"), "videos", cfg, store, log=lambda s: None)
    # two demos: episode 0 labelled, episode 1 held out; the fixture's dims 1-4 are constant within an episode
    # (dim 1 differs between them: z-scored by the 1e-6 floor it was a held-out MSE of 2e6 and an r of 0/0)
    demos = ingest_lerobot(write_v21(tmp_path / "d", lengths=(30, 34)), "demos", cfg, store, log=lambda s: None)
    art = build(latent.LATENT, cfg, 0, store, {"videos": videos, "demos": demos}, log=lambda s: None)
    assert art.inputs == {"videos": videos.id, "demos": demos.id}
    m = art.metrics
    assert m["action/labelled_episodes"] == 1 and m["action/train_episodes"] == 1
    # at 5 Hz the 30- and 34-step 10 Hz episodes have 15 and 17 steps: 12 and 14 clips of 4 frames at stride 1
    assert m["action/labelled_clips"] == 12 and m["action/heldout_clips"] == 14 and m["action/varying_dims"] == 3
    assert np.isfinite(m["action/loss"]) and 0 < m["action/loss"] < 10
    assert np.isfinite(m["action/heldout_mse"]) and 0 < m["action/heldout_mse"] < 10
    assert -1 <= m["action/heldout_corr"] <= 1
    info = json.loads(art.file("action_head.json").read_text())
    assert info["episodes"] == [0] and info["varying_dims"] == [0, 5, 6]
    assert len(info["stats"]["mean"]) == info["shape"]["action_dim"] == 7
    rows = [json.loads(x) for x in art.file("metrics.jsonl").read_text().splitlines()]
    assert rows and all(np.isfinite(r["action_loss"]) for r in rows)
    # the saved head and the saved LAM are the trained ones: they give the manifest's held-out score again
    shape = ActionHeadShape(**info["shape"])
    head = load_npz_model(lambda: ActionHead(shape, rngs=nnx.Rngs(0)), art.file("action_head.npz"))
    lab = latent.labelled_demos(cfg, {"demos": demos}, 0)
    again_scores = latent.head_scores(SupervisedLAM(load_lam(art), head), lab["held"], lab["stats"], [0, 5, 6], 0)
    assert again_scores["heldout_mse"] == pytest.approx(m["action/heldout_mse"], rel=1e-5)
    # the LAM alone is the artifact's model: labelling reads it as before
    labels = build(latent.LABELS, cfg, 0, store, {"lam": art, "videos": videos}, log=lambda s: None)
    assert labels.metrics["frame_stride"] == 1 and labels.metrics["codebook_size"] == 8
    # the same config and inputs give the same id and the same payload, byte for byte
    again = build(latent.LATENT, cfg, 0, Store(tmp_path / "again"), {"videos": videos, "demos": demos})
    assert again.id == art.id and again.manifest["payload_digest"] == art.manifest["payload_digest"]
    payload = _payload(art)
    assert {"action_head.npz", "params.npz", "codes.json"} <= set(payload) and payload == _payload(again)
    unsupervised = latent.LATENT.config_of(C.override(cfg, {"latent.action_weight": 0.0}))
    assert unsupervised != latent.LATENT.config_of(cfg)
