"""`evals.policy_offline` on the tiny store: chunk errors per dimension and position, and with shuffled inputs."""

from pathlib import Path

import numpy as np
import pytest

from evals import policy_offline as O
from vipra_jax import config as C
from vipra_jax.artifacts import Artifact
from vipra_jax.models.batch import Observation, Text


@pytest.fixture(scope="module")
def policy(finetuned):
    return finetuned  # the tiny FM policy itself (other tests add AR and other variants to the store)


@pytest.mark.slow
def test_offline_errors_per_dimension_position_and_shuffled_input(policy):
    store, art = policy
    errors = O.chunk_errors(store, art, windows=64)
    assert set(errors) == {"train", "val"}
    assert errors["train"]["true"].shape == (64, 14, 7) and errors["val"]["true"].shape == (32, 14, 7)
    for split in errors.values():
        assert all(np.isfinite(split[v]).all() and (split[v] >= 0).all() for v in O.VARIANTS)
        # another window's image tokens change the sampled chunks (same noise): the policy reads its frames
        assert not np.allclose(split["true"], split["shuffled_images"])
    again = O.chunk_errors(store, art, windows=64)  # fixed windows and noise: the same numbers
    np.testing.assert_array_equal(again["val"]["true"], errors["val"]["true"])

    s = O.summarise(errors)
    targets = errors["train"]["actions"].reshape(-1, 7)
    # the demos' rotation about x and y never moves: those dims are normalised to zero and left out
    assert s["live_dims"] == [d for d in range(7) if targets[:, d].std() > 1e-6] and 3 not in s["live_dims"]
    live = s["live_dims"]
    assert s["train"]["mean_predictor_mse"] == pytest.approx(float((targets[:, live] ** 2).mean()), rel=1e-6)
    t = s["val"]["true"]
    assert len(t["mse_per_dim"]) == 7 and len(t["mse_per_position"]) == 14
    assert t["mse"] == pytest.approx(float(np.mean(t["mse_per_position"])), rel=1e-3)
    assert t["first_action_mse"] == pytest.approx(t["mse_per_position"][0], rel=1e-3)
    assert "| val | 32 |" in O.table("x", s)


def test_shuffling_rolls_only_the_named_part():
    text = Text(valid=np.ones((40, 3), bool), ids=np.arange(120).reshape(40, 3))
    obs = Observation(text, frames=np.arange(80).reshape(40, 2, 1))
    s = O.shuffled(obs, "images")
    assert s.frames[0, 0, 0] == 2 * (40 - O.SHIFT) and (s.frames != obs.frames).all()
    assert s.text is obs.text
    t = O.shuffled(obs, "text")
    assert t.frames is obs.frames and t.text.ids[0, 0] == 3 * (40 - O.SHIFT) and t.text.valid.all()
    with pytest.raises(ValueError, match="part 'actions'"):
        O.shuffled(obs, "actions")


def test_an_ar_policy_is_refused_with_its_name(tmp_path):
    cfg = C.to_dict(C.override(C.preset("tiny"), {"finetune.model.head": "ar"}))
    art = Artifact(Path(tmp_path), {"id": "abc", "stage": "finetune", "config": cfg, "inputs": {}})
    with pytest.raises(ValueError, match="finetune/abc: finetune.model.head 'ar'"):
        O.chunk_errors(None, art)
    assert O.main(["--store", str(tmp_path)]) == 2  # an empty store: one line, no traceback
