"""LAOM-style action supervision of the LAM (`latent.action_weight`, the latent stage's optional `demos` input) and
the frame stride's labelling (docs/latent_actions.md, "A little action supervision")."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from evals.lam_controlled import bench_config, square_clips, train_lam
from stages import latent
from vipra_jax import config as C
from vipra_jax.config import ConfigError
from vipra_jax.data.clips import gap_actions
from vipra_jax.models.lam_action_head import SupervisedLAM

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
    from episodes import make_episode  # noqa: PLC0415

    eps = [make_episode(num_steps=n, size=16, seed=i) for i, n in enumerate((9, 23, 5))]
    flat = np.concatenate([ep.frames for ep in eps])
    offsets = np.cumsum([0] + [ep.num_steps for ep in eps])[:-1]
    want = np.concatenate([o + latent.label_windows(ep.num_steps, 4, 3) for o, ep in zip(offsets, eps, strict=True)])
    got = []
    for frames, idx, valid in latent._window_batches(iter(eps), 4, 6, 3):
        got.append(frames[idx[:valid]])
    np.testing.assert_array_equal(np.concatenate(got), flat[want])
