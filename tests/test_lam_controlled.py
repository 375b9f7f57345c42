"""The controlled LAM benchmark's fast version (evals/lam_controlled.py at 32², a few hundred steps): the chosen LAM's
codes separate the motions where the official layout's are fixed by the transition's place, and the `latent`
stage's gates catch the official layout."""

import numpy as np
import pytest

from evals import lam_controlled as lc
from stages.latent import collapse_findings, decoder_findings
from vipra_jax import config as C

STEPS = 200


@pytest.fixture(scope="module")
def rows():
    return {
        name: lc.run_variant(
            name, lc.VARIANTS[name], preset="tiny", size=32, steps=STEPS, train_clips=192, held_clips=96, seed=0
        )
        for name in ("official", "chosen")
    } | {
        "mse": lc.run_variant(
            "mse",
            lc.VARIANTS["position_free+residual+previous+mse"],
            preset="tiny",
            size=32,
            steps=STEPS,
            train_clips=192,
            held_clips=96,
            seed=0,
        )
    }


def test_the_benchmarks_chosen_lam_is_the_presets_and_official_is_the_paper_layout():
    for name in ("cpu", "small"):  # the benchmark's chosen LAM is the presets' LAM
        assert C.to_dict(lc.bench_config(name, 32, 10, lc.VARIANTS["chosen"])) == C.to_dict(
            lc.bench_config(name, 32, 10, {})
        )
    # tiny's (a 30-step smoke run) is the same with MSE pixels
    assert C.to_dict(lc.bench_config("tiny", 32, 10, lc.VARIANTS["position_free+residual+previous+mse"])) == (
        C.to_dict(lc.bench_config("tiny", 32, 10, {}))
    )
    paper = lc.bench_config("paper", 32, 10, {})
    official = lc.bench_config("tiny", 32, 10, lc.VARIANTS["official"])
    for key in lc.OFFICIAL:
        section, _, leaf = key.rpartition(".")
        part = official.latent.model if section.endswith("model") else official.latent
        want = paper.latent.model if section.endswith("model") else paper.latent
        assert getattr(part, leaf) == getattr(want, leaf), key


def test_the_clips_move_as_labelled():
    side, step = 32 // 5, 32 // 8
    clips, labels = lc.square_clips(40, 4, 32, seed=0)
    assert set(labels.tolist()) == set(lc.SQUARE_LABELS)
    for clip, label in zip(clips, labels, strict=True):
        if label == lc.STILL:
            assert (clip == clip[:1]).all()
            continue
        for t in range(3):  # every step: the square's old and new strips change, `step` px each
            ys, xs = np.nonzero((clip[t + 1] != clip[t]).any(-1))
            along, across = (xs, ys) if lc._MOVES[int(label)][1] else (ys, xs)
            assert np.ptp(across) == side - 1 and np.ptp(along) == side + step - 1
            moved = along.mean() - (along.min() + along.max()) / 2  # 0: both strips, symmetric
            assert abs(moved) < 1e-9
    grips, glabels = lc.gripper_clips(40, 4, 32, seed=0)
    bar_h, g_step = 32 // 3, 32 // 16
    assert set(glabels.tolist()) == set(lc.GRIPPER_LABELS)
    for clip, label in zip(grips, glabels, strict=True):
        changed = [(clip[t + 1] != clip[t]).any(-1).sum() for t in range(3)]
        # two bars of width g_step each move by g_step: each leaves g_step columns and enters g_step others
        assert changed == ([0] * 3 if label == lc.STILL else [2 * bar_h * 2 * g_step] * 3)


def test_the_code_table_and_mutual_information_on_known_codes():
    codes = np.array([[0, 1], [0, 1], [2, 3], [2, 3], [4, 4]])
    labels = np.array([1, 1, 2, 2, 0])
    table = lc.fit_code_table(codes, labels)
    assert lc.predict_code_table(table, np.array([[0, 1], [2, 3], [2, 1], [4, 4]])).tolist()[:2] == [1, 2]
    mi, h = lc.mutual_information_bits(codes, labels)
    np.testing.assert_allclose(mi, h)  # the codes determine the label
    mi0, _ = lc.mutual_information_bits(np.zeros((4, 2), int), np.array([0, 1, 2, 3]))
    assert mi0 == 0.0


def test_the_chosen_lam_separates_the_motions_and_the_official_does_not(rows):
    official, chosen = rows["official"], rows["chosen"]
    # the official layout's codes are those of the clip held still: motion does not reach them
    assert official["static_agreement_transition"] >= 0.5 and official["mutual_information_bits"] < 1.0
    # the chosen layout's codes differ from the still clip's and carry most of the label's information
    assert chosen["static_agreement_transition"] <= 0.2
    assert (
        chosen["mutual_information_bits"] >= 1.5
        and chosen["mutual_information_bits"] >= 3 * official["mutual_information_bits"]
    )
    assert chosen["direction_accuracy"] >= 1.5 * 0.2 and chosen["direction_accuracy"] > official["direction_accuracy"]
    assert chosen["perplexity_given_transition"] > 2 * official["perplexity_given_transition"]
    # it starts at the copy and stays near it, where the official decoder renders the whole scene, far worse
    assert official["l1_over_copy"] > 2.0 and chosen["l1_over_copy"] < 0.5 * official["l1_over_copy"]


def test_the_stage_gates_catch_the_official_layout(rows):
    official = rows["official"]
    collapse = collapse_findings(official, min_perplexity=4.0, max_static_agreement=0.8)
    assert any("held still" in f for f in collapse)
    decoder = decoder_findings(official, max_l1_over_copy=1.0, min_shuffled_l1_ratio=1.1)
    assert any("copy-L1" in f for f in decoder) and any("does not need the codes" in f for f in decoder)


def test_berhu_removes_the_faint_correction_that_mse_leaves_on_the_static_pixels(rows):
    """Why the MSE decoder loses to the copy: most of its excess L1 sits on pixels that do not change (the copy is
    exact there); berHu, L1 on small errors, pulls them back to the copy while still learning the motion."""
    mse, berhu = rows["mse"], rows["chosen"]  # the presets' LAM before, and now
    assert mse["static_l1"] > 0.3 * mse["l1"]  # the floor: a third or more of the MSE decoder's L1
    assert mse["changed_l1"] < mse["copy_changed_l1"]  # ... where it beats the copy on the pixels that change
    assert berhu["static_l1"] < 0.6 * mse["static_l1"] and berhu["l1_over_copy"] < mse["l1_over_copy"]
    assert berhu["changed_l1"] < berhu["copy_changed_l1"]  # not the plain copy: the codes still move pixels
