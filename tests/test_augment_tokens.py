"""benchmarks/augment_tokens.py: the share of a frame's tokens an augmentation changes, against the motion's."""

import json
import sys
from pathlib import Path

import jax.numpy as jnp
import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "benchmarks"))
import augment_motion  # noqa: E402
import augment_tokens as T  # noqa: E402


def _pixel_tokens(x):
    """A stand-in tokenizer whose tokens are known: one token a pixel, its red level in 8 steps."""
    return jnp.floor(x[..., 0] * 7.999).astype(jnp.int32)


@pytest.mark.slow
def test_the_shares_are_the_changed_tokens_and_one_draw_keeps_a_still_pair_still(collected):
    _, _, demos = collected
    pairs = augment_motion.frame_pairs(demos, 32, seed=0)
    rows = T.measure(_pixel_tokens, pairs, seed=0)
    assert [r["augment"] for r in rows] == [name for name, _ in T.WAYS]
    by = {r["augment"]: r for r in rows}
    tok = np.floor(pairs[..., 0].astype(np.float32) / 255 * 7.999)  # what the stand-in gives, computed here
    motion = float((tok[:, 1] != tok[:, 0]).mean())
    none = by["none"]
    assert none["frame_changed"] == 0
    assert (
        none["pair_changed_each"] == pytest.approx(motion)
        and none["pair_changed_together"] == none["pair_changed_each"]
    )
    assert none["tokens_per_frame"] == 64 * 64 and none["pairs"] == len(pairs)
    assert by["crop + colour (finetune.augment)"]["frame_changed"] > 0.2  # the crop moves most pixels' levels
    # a still pair (frame t twice): with one draw its two frames' tokens stay equal, with two they do not
    still = np.repeat(pairs[:, 1:], 2, axis=1)
    for r in T.measure(_pixel_tokens, still, seed=1)[1:]:
        assert r["pair_changed_together"] == 0, r["augment"]
        assert r["pair_changed_each"] > 0.01, r["augment"]
    assert "| none | 0.0 % |" in T.table(rows)


@pytest.mark.slow
def test_the_command_reads_the_stores_tokenizer_and_appends_rows(tokenized, collected, tmp_path, capsys):
    store, tok, _, _ = tokenized
    _, _, demos = collected
    out = tmp_path / "rows.jsonl"
    argv = ["--store", str(store.root), "--demos", demos.id[:8], "--tokenizer", tok.id[:8], "--pairs", "8"]
    assert T.main([*argv, "--out", str(out)]) == 0
    text = capsys.readouterr().out
    assert text.startswith(f"demos/{demos.id}, tokenizer/{tok.id}: 8 frame pairs") and "| shift 1 px |" in text
    rows = [json.loads(line) for line in out.read_text().splitlines()]
    assert len(rows) == len(T.WAYS) and {(r["demos"], r["tokenizer"]) for r in rows} == {(demos.id, tok.id)}
    assert rows[0]["frame_changed"] == 0 and all(0 <= r["pair_changed_each"] <= 1 for r in rows)
    assert T.main([*argv[:4], "--tokenizer", "ffffffff"]) == 2
    assert (
        capsys.readouterr().err.strip() == f"error: tokenizer/ffffffff: no artifact id starts with this in {store.root}"
    )
