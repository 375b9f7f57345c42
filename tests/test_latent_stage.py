"""`make latent` on the tiny preset: train the LAM on the collected videos, label videos and demos, analyse."""

import json

import numpy as np
import pytest

from evals import latent_analysis
from stages import latent
from stages.runner import build
from vipra_jax import config as C
from vipra_jax.artifacts import Store
from vipra_jax.data import episode_paths, read_episode
from vipra_jax.loaders.lam import load_lam


@pytest.mark.slow
def test_tiny_latent_trains_and_reports_codes(trained):
    store, videos, _, lam, _, _ = trained
    cfg = C.preset("tiny").latent
    m, run = cfg.model, cfg.run
    rows = [json.loads(line) for line in lam.file("metrics.jsonl").read_text().splitlines()]
    assert [r["step"] for r in rows] == list(range(run.log_every, run.steps + 1, run.log_every))
    # it learns: the pixel term it trains (MSE from the copy in the tiny preset's residual LAM) plus LPIPS falls (the
    # flow term kicks in mid-run, so the whole loss need not)
    objective = [r["pixel"] + cfg.lpips_weight * r["lpips"] for r in rows]
    assert objective[-1] < objective[0]
    assert rows[0]["flow_weight"] == 0 and rows[-1]["flow_weight"] > 0  # the flow term kicked in mid-run
    assert all(np.isfinite(r["loss"]) for r in rows)
    codes = json.loads(lam.file("codes.json").read_text())
    assert sum(codes["counts"]) == codes["clips"] * (cfg.frames - 1) * m.code_grid**2
    assert 1.0 <= codes["perplexity"] <= m.codebook_size
    assert np.array(codes["counts_per_position"]).shape == (m.code_grid**2, m.codebook_size)
    dec = codes["decoder"]  # the decoder gate's numbers, in codes.json and the manifest
    assert (
        set(dec)
        == {
            *("l1", "shuffled_l1", "copy_l1", "l1_over_copy", "shuffled_l1_ratio"),
            *("static_l1", "changed_l1", "copy_changed_l1", "changed_fraction"),  # where the L1 is lost to the copy
        }
        and dec["copy_l1"] > 0
    )
    np.testing.assert_allclose(dec["l1_over_copy"], dec["l1"] / dec["copy_l1"], rtol=1e-9)
    np.testing.assert_allclose(dec["static_l1"] + dec["changed_l1"], dec["l1"], rtol=1e-6)
    assert lam.metrics["decoder/l1"] == dec["l1"] and lam.metrics["decoder/failed"] == bool(
        lam.metrics["decoder/findings"]
    )
    assert not (store.root / ".work" / "latent" / lam.id).exists()  # checkpoints removed once the artifact exists
    model = load_lam(lam)
    assert model.shape.codebook_size == m.codebook_size


@pytest.mark.slow
def test_labels_hold_14_transitions_of_codes_per_step(trained):
    _, videos, demos, lam, labels, demo_labels = trained
    horizon, c = C.preset("tiny").data.horizon, C.preset("tiny").latent.model.code_grid ** 2
    for art, source in ((labels, videos), (demo_labels, demos)):
        with np.load(art.file("labels.npz")) as z:
            names = sorted(z.files)
            assert names == sorted(str(p.relative_to(source.path)) for p in episode_paths(source.path / "episodes"))
            first = z[names[0]]
        ep = read_episode(source.path / names[0])
        assert first.shape == (ep.num_steps, horizon, c) and first.dtype == np.uint8
        assert first.max() < C.preset("tiny").latent.model.codebook_size == art.metrics["codebook_size"]
    # the labeller's windows: [t-1 .. t+14] clamped; transitions t -> t+1 .. t+13 -> t+14 are kept
    w = latent.label_windows(20, horizon)
    assert w.shape == (20, 16) and list(w[0, :3]) == [0, 0, 1] and list(w[3]) == list(range(2, 18))
    assert w[-1].max() == 19 and w[-1].min() == 18


@pytest.mark.slow
def test_latent_and_labels_are_bitwise_reproducible(trained, tmp_path):
    _, videos, demos, lam, labels, _ = trained
    fresh = Store(tmp_path)
    again = build(latent.LATENT, C.preset("tiny"), 0, fresh, {"videos": videos})
    assert again.id == lam.id and again.manifest["payload_digest"] == lam.manifest["payload_digest"]
    lab = build(latent.LABELS, C.preset("tiny"), 0, fresh, {"lam": again, "videos": videos})
    assert lab.manifest["payload_digest"] == labels.manifest["payload_digest"]


@pytest.mark.slow
def test_latent_analysis_writes_its_figures(trained, tmp_path):
    store, _, demos, lam, _, _ = trained
    result, out = latent_analysis.analyse(store, lam.id, demos.id, None, tmp_path / "report")
    assert {p.name for p in out.iterdir()} == {"code_usage.png", "transfer.png", "probe.json", "probe.png"}
    mse = result["probe_test_mse"]
    assert set(mse) == {lam.id, "random_init"} and all(np.isfinite(v) and v > 0 for v in mse.values())
    up = np.array(result["usage_by_direction"]["up"])
    assert up.shape == (4, 8) and (up.sum(1) == up.sum(1)[0]).all()  # every token position counts each step
    # every demo and both models (trained, random-init) through one traced program per model structure, not one
    # per episode: the per-call jit this replaced took longer than the GPU step's 300 s on the small demos
    assert 1 <= latent_analysis._encode_pairs._cache_size() <= 2
