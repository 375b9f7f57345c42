"""AR action bins on tied data: a binary gripper, constant dimensions and exact zeros decode to themselves."""

import jax.numpy as jnp
import numpy as np
import pytest

from vipra_jax.data.chunk_batch import chunk_batch
from vipra_jax.models.action_norm import ActionBins, ActionStats
from vipra_jax.models.batch import Observation, Text, TokenBatch


def _demo_actions(n=3000, seed=0):
    """Bridge-like actions: dx continuous, dy 40 % exact zeros, dz constant 0, rotations small, gripper +-1."""
    r = np.random.default_rng(seed)
    a = np.zeros((n, 7), np.float32)
    a[:, 0] = r.normal(0.002, 0.01, n)
    a[:, 1] = np.where(r.random(n) < 0.4, 0.0, r.normal(0.0, 0.01, n))
    a[:, 3:6] = r.normal(0.0, 0.02, (n, 3))
    a[:, 6] = np.where(r.random(n) < 0.3, -1.0, 1.0)  # closed 30 % of the time
    return a


@pytest.mark.parametrize("n_bins", [2, 8, 256])
def test_tied_values_round_trip_exactly(n_bins):
    a = _demo_actions()
    stats = ActionStats.fit(a)
    z = stats.normalize(a).astype(np.float32)
    bins = ActionBins.fit(z, n_bins)
    back = bins.decode(bins.encode(z))
    np.testing.assert_array_equal(back[:, 6], a[:, 6])  # the gripper closes (-1) and opens (+1)
    np.testing.assert_array_equal(back[:, 2], 0.0)  # a constant dimension decodes to exactly its value
    raw = stats.denormalize(back)
    np.testing.assert_array_equal(raw[:, 6], a[:, 6])
    np.testing.assert_array_equal(raw[:, 2], a[:, 2])
    zero = a[:, 1] == 0
    if n_bins >= 8:  # a tied value gets its own bin once it spans two quantile edges (mass >= 2 / bins)
        np.testing.assert_array_equal(back[zero, 1], z[zero, 1])
        np.testing.assert_allclose(raw[zero, 1], 0.0, atol=1e-9)
    else:  # two bins: the zeros share one with other values, and decode to that bin's mean
        assert np.abs(raw[zero, 1]).max() < 0.01


def test_bins_decode_to_the_mean_of_their_training_values():
    r = np.random.default_rng(1)
    z = r.normal(size=(4000, 2))
    bins = ActionBins.fit(z, 16)
    tok = bins.encode(z)
    for d in range(2):
        means = np.array([z[tok[:, d] == k, d].mean() for k in range(16)])
        np.testing.assert_allclose(np.asarray(bins.values)[d], means, rtol=1e-12, atol=1e-12)
    # continuous data: every bin is filled, and each value lies in its own bin
    np.testing.assert_array_equal(bins.encode(np.asarray(bins.values).T), np.tile(np.arange(16)[:, None], (1, 2)))


def test_the_ar_path_closes_the_gripper_in_jax_and_in_the_training_batches():
    a = _demo_actions(600, seed=2)
    stats = ActionStats.fit(a)
    bins = ActionBins.fit(stats.normalize(a), 256)
    tok = bins.encode(stats.normalize(a).astype(np.float32))
    # what the policy does on device: decode tokens in jax, then un-normalise
    out = np.asarray(stats.denormalize(bins.decode(jnp.asarray(tok))))
    np.testing.assert_array_equal(out[:, 6], a[:, 6])
    np.testing.assert_array_equal(out[:, 2], 0.0)
    assert set(np.unique(out[:, 6])) == {-1.0, 1.0}

    # the finetune stage's batches tokenise the same way
    class Windows:
        def gather(self, ids):
            obs = Observation(Text(np.ones((len(ids), 1), bool), ids=np.zeros((len(ids), 1), np.int32)))
            return TokenBatch(obs, actions=a[ids][:, None], action_mask=np.ones((len(ids), 1), bool))

    _, actions = chunk_batch(Windows(), np.arange(10), stats, bins, future=False)
    np.testing.assert_array_equal(actions.tokens.reshape(10, 7), tok[:10])


def test_empty_bins_decode_inside_the_data_range_and_json_round_trips():
    z = np.concatenate([np.full(900, -1.0), np.linspace(0.0, 1.0, 100)])[:, None]
    bins = ActionBins.fit(z, 32)
    v = np.asarray(bins.values)[0]
    assert v.min() >= -1.0 and v.max() <= 1.0
    assert bins.decode(bins.encode(np.array([[-1.0]])))[0, 0] == -1.0
    again = ActionBins.from_json(bins.to_json().decode())
    assert again == bins
    np.testing.assert_array_equal(again.decode(again.encode(z)), bins.decode(bins.encode(z)))


def test_bins_refuse_the_old_format_and_bad_input():
    with pytest.raises(ValueError, match="bins.json: no 'values'"):
        ActionBins.from_json('{"edges": [[0.0]], "centres": [[-0.5, 0.5]]}')
    with pytest.raises(ValueError, match=r"expected actions \[N, A\]"):
        ActionBins.fit(np.zeros((0, 7)), 8)
    with pytest.raises(ValueError, match="bins >= 2"):
        ActionBins.fit(np.zeros((5, 7)), 1)
