"""Instruction encoders: the MiniLM JAX BERT against sentence-transformers' numbers, and the instruction BPE."""

import numpy as np
import pytest

from vipra_jax.models.text import BPETokenizer, MiniLM, TextEncoderError

INSTRUCTIONS = [
    "put the spoon on the towel",
    "put carrot on plate",
    "stack the green block on the yellow block",
    "put eggplant into yellow basket",
]


@pytest.fixture(scope="module")
def minilm():
    return MiniLM()


def test_minilm_sentence_embeddings_match_sentence_transformers(minilm):
    # docs/sources.md §6: sentence-transformers 6.3.0 (torch) on the same weights gives these cosines
    e = minilm.sentence_embedding(["pick up the red block", "grasp the red cube", "The weather is sunny today"])
    assert e.shape == (3, 384)
    np.testing.assert_allclose(np.linalg.norm(e, axis=1), 1.0, atol=1e-5)
    assert abs(float(e[0] @ e[1]) - 0.542) < 2e-3
    assert abs(float(e[0] @ e[2]) - 0.075) < 2e-3


def test_minilm_features_are_padded_and_truncated_keeping_sep(minilm):
    ids, mask = minilm.ids(["put carrot on plate", "stack the green block on the yellow block"], 7)
    assert ids[0, 0] == 101 and ids[0, 5] == 102 and ids[0, 6] == 0  # [CLS] put carrot on plate [SEP] [PAD]
    assert mask[0].tolist() == [1, 1, 1, 1, 1, 1, 0]
    assert ids[1, -1] == 102 and mask[1].all()  # truncated, [SEP] kept
    feats, valid = minilm.features(["put carrot on plate"], 8)
    assert feats.shape == (1, 8, 384) and (feats[0, ~valid[0]] == 0).all() and np.abs(feats[0, valid[0]]).max() > 0.1


def test_minilm_missing_weights_name_the_file(tmp_path):
    with pytest.raises(TextEncoderError, match="tokenizer.json does not exist"):
        MiniLM(tmp_path)


def test_bpe_is_deterministic_and_round_trips_unseen_text():
    a = BPETokenizer.train(INSTRUCTIONS * 3, 300)
    b = BPETokenizer.train(list(reversed(INSTRUCTIONS)), 300)
    assert a.spec == b.spec  # depends on the set of instructions only
    ids, valid = a.encode([*INSTRUCTIONS, "place the carrot onto the plate"], 16)
    assert ids.shape == (5, 16) and (ids[:, 0] == BPETokenizer.BOS).all()
    assert (ids[valid] != BPETokenizer.PAD).all() and (ids[~valid] == BPETokenizer.PAD).all()
    for row, text in zip(ids, [*INSTRUCTIONS, "place the carrot onto the plate"], strict=True):
        assert a.decode(row) == text  # byte-level: words never seen in training still encode and decode
    # the training instructions compress to fewer tokens than unseen text of the same length
    assert valid[1].sum() < len("put carrot on plate") // 2
    short, _ = a.encode(["stack the green block on the yellow block"], 4)
    assert short.shape == (1, 4)


def test_tokenizers_1x_gets_one_line_naming_the_version(monkeypatch):
    import tokenizers

    monkeypatch.setattr(tokenizers, "__version__", "1.0.0")
    with pytest.raises(TextEncoderError, match=r"tokenizers 1\.0\.0 is installed, vipra-jax needs 0\.x"):
        BPETokenizer.train(["pick up the spoon"], 64)
