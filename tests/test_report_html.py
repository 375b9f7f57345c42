"""report.html: the report's data as tables, bars, curves, code usage and playable montages, in a real browser.

A toy store (a training stage with a log and code counts -> two evaluations with H.264 montages -> a report) feeds
the page through the same `gather` the pipeline uses; headless Chromium (`make browser`) then loads the page and
the videos must play. The report of the real tiny chain is rendered in tests/test_eval_stage.py's group.
"""

from __future__ import annotations

import json
import re
from pathlib import Path

import numpy as np
import pytest
from browser import chromium, load_page

from evals import report_html as H
from evals.video import write_montage
from stages.runner import Payload, Stage, build
from vipra_jax import config as C
from vipra_jax.artifacts import Store

ARTIFACT_DIR = Path(__file__).resolve().parent / "artifacts"  # kept after the run: the browser's screenshot


def _interval(k, n):
    p = k / n
    return {"rate": p, "k": k, "n": n, "lo": max(0.0, p - 0.2), "hi": min(1.0, p + 0.25)}


def _summary(policy: str, scale: float) -> dict:
    rows = {
        task: {
            "success": _interval(int(round(scale * i)), 8),
            "grasp": _interval(min(8, int(round(scale * i)) + 2), 8),
            "moved_wrong": _interval(1, 8),
        }
        for i, task in enumerate(("stack_cube", "carrot_on_plate", "spoon_on_towel", "eggplant_in_basket"), 1)
    }
    rows["average"] = {"success": _interval(3, 32), "grasp": _interval(9, 32), "moved_wrong": _interval(4, 32)}
    return {
        "policy": {"artifact": policy, "head": "fm"},
        "episodes": 32,
        "table": {"grid": rows},
        "jerk": [0.1, 0.2, 0.3, 0.01, 0.02, 0.03, 0.5],
    }


def _toy_train(cfg, inputs, seed):
    rows = [{"step": s, "loss": 2.0 / (1 + s), "loss/recon": 1.0 / (1 + s), "lr": 1e-3} for s in range(0, 50, 5)]
    codes = {"counts": [5, 0, 9, 2], "perplexity": 2.7, "unique_codes": 3, "per_position": [[5, 0], [9, 2]]}
    return Payload(
        files={
            "metrics.jsonl": "".join(json.dumps(r) + "\n" for r in rows).encode(),
            "codes.json": json.dumps(codes).encode(),
        },
        metrics={},
    )


def _toy_eval(cfg, inputs, seed):
    policy = f"toy_policy/{inputs['policy'].id}"
    clips = np.zeros((2, 6, 16, 16, 3), np.uint8)
    for t in range(6):
        clips[:, t, 2 * t : 2 * t + 4, 4:8] = (200, 40, 40)
    return Payload(
        files={
            "summary.json": json.dumps(_summary(policy, 0.5 + seed)).encode(),
            "montage.mp4": lambda p: write_montage(p, clips, fps=5, cols=2, labels=["a ok", "b fail"]),
        },
        metrics={},
    )


def _toy_report(cfg, inputs, seed):
    data = {}
    for role, art in inputs.items():
        s = json.loads(art.file("summary.json").read_text())
        data[{"vipra_fm": "ViPRA-FM", "scratch_fm": "Scratch-FM"}[role]] = s
    data["ViPRA-FM"]["funnel"] = {"grid": {"stack_cube": {"reached": 8, "grasped": 3, "placed": 1}}}
    data["Baseline"] = _summary("toy_policy/none", 0.2)  # a column no report stage has today
    gaps = [
        {"a": "ViPRA-FM", "b": "Scratch-FM", "variant": "grid", "points": 5.7, "intervals_apart": False,
         "paired": {"diff": 0.057, "lo": 0.009, "hi": 0.106, "pairs": 960, "clusters": 96}},
        {"a": "ViPRA-FM", "b": "Scratch-FM", "variant": "held_out", "points": -1.0, "intervals_apart": False,
         "paired": None},
    ]  # fmt: skip
    files = {"report.json": json.dumps(data).encode(), "report.md": b"# toy report\n", "gaps.json": json.dumps(gaps)}
    return Payload(files={k: v.encode() if isinstance(v, str) else v for k, v in files.items()}, metrics={})


TRAIN = Stage("toy_policy", 1, (), {}, _toy_train)
EVAL = Stage("toy_eval", 1, (), {"policy": "toy_policy"}, _toy_eval)
REPORT = Stage("toy_report", 1, (), {"vipra_fm": "toy_eval", "scratch_fm": "toy_eval"}, _toy_report)


@pytest.fixture(scope="module")
def toy_report(tmp_path_factory):
    store = Store(tmp_path_factory.mktemp("store"))
    cfg = C.preset("tiny")
    policy = build(TRAIN, cfg, 0, store, {})
    evals = {role: build(EVAL, cfg, seed, store, {"policy": policy}) for seed, role in enumerate(REPORT.inputs)}
    return store, build(REPORT, cfg, 0, store, evals)


def test_gather_reads_the_report_and_everything_upstream(toy_report):
    store, report = toy_report
    page = H.gather(store, report)
    assert set(page.data) == {"ViPRA-FM", "Scratch-FM", "Baseline"}
    assert list(page.montages) == ["ViPRA-FM", "Scratch-FM"]  # each eval's montage under its column's label
    assert all(m[4:8] == b"ftyp" for m in page.montages.values())
    assert [c.artifact.split("/")[0] for c in page.curves] == ["toy_policy"]  # the shared policy, once
    assert sorted(page.curves[0].used_by) == ["Scratch-FM", "ViPRA-FM"] and len(page.curves[0].rows) == 10
    assert page.codes[0][1]["counts"] == [5, 0, 9, 2]
    assert page.markdown == "# toy report\n"


def _cells(doc: str) -> list[str]:
    return re.findall(r"<t[dh][^>]*>([^<]*)</t[dh]>", doc)


def test_render_shows_every_column_row_and_extra_table_from_the_data(toy_report):
    store, report = toy_report
    page = H.gather(store, report)
    doc = H.render(page)
    cells = _cells(doc)
    # columns and rows come from the data: the added Baseline column and moved_wrong metric are there
    for name in ("ViPRA-FM", "Scratch-FM", "Baseline", "StackG2Y", "Eggplant2Bask", "AVG"):
        assert name in cells, name
    v = page.data["Scratch-FM"]["table"]["grid"]["carrot_on_plate"]["success"]
    assert f"{100 * v['rate']:.1f} [{100 * v['lo']:.0f}–{100 * v['hi']:.0f}]" in cells
    assert "moved_wrong (%, Wilson 95 %)" in doc
    # the funnel one summary carries gets a table of its own: rows its keys, columns the union of theirs
    assert "ViPRA-FM: more" in doc and {"reached", "grasped", "placed", "8", "3"} <= set(cells)
    # bars: one rect per (task incl. AVG, column) with an interval, for success and for grasp
    bars = re.findall(r"<rect x=\"[\d.]+\" y=\"[\d.]+\" width=\"12\"", doc)
    assert len(bars) == 2 * 5 * 3
    assert doc.count("<video ") == 2 and doc.count("data:video/mp4;base64,") == 2
    assert "<polyline" in doc and "code usage over ? clips" in doc
    assert "http://" not in doc.replace("http://www.w3.org/2000/svg", "") and "https://" not in doc
    # the report's differences: the paired interval and whether it clears 0, a dash where the episodes differ
    assert "<h2>Differences</h2>" in doc
    i = cells.index("ViPRA-FM − Scratch-FM")
    assert cells[i : i + 12] == [
        "ViPRA-FM − Scratch-FM", "grid", "+5.7", "overlap", "[+0.9, +10.6]", "excludes 0",
        "ViPRA-FM − Scratch-FM", "held_out", "-1.0", "overlap", "–", "–",
    ]  # fmt: skip


def test_generic_tables_take_any_nesting():
    doc = H.generic({"grid": {"a": {"x": 1, "y": 0.5}, "b": {"y": 2}}, "list": [1, 2], "flag": True})
    assert _cells(doc) == ["", "x", "y", "a", "1", "0.5", "b", "–", "2", "", "0", "1", "", "1", "2"]
    assert "<h4>flag</h4><p>true</p>" in doc


def test_line_chart_goes_log_when_values_span_decades():
    doc = H.line_chart({"loss": [(0, 100.0), (10, 1.0), (20, 0.5)]}, "loss")
    assert "(log)" in doc and doc.count("<polyline") == 1
    assert "(log)" not in H.line_chart({"x": [(0, 1.0), (1, 2.0)]}, "x")
    assert H.line_chart({"x": []}, "x") == ""


VIDEO_STATE = """Promise.all([...document.querySelectorAll('video')].map(v => new Promise(ok => {
  const done = () => ok({duration: v.duration, error: v.error && v.error.message, w: v.videoWidth});
  if (v.readyState >= 1 || v.error) return done();
  v.addEventListener('loadedmetadata', done); v.addEventListener('error', done); setTimeout(done, 20000);
}))).then(videos => ({videos, tables: document.querySelectorAll('table').length,
  svgs: document.querySelectorAll('svg').length, height: document.body.scrollHeight,
  differences: [...document.querySelectorAll('h2')].filter(h => h.textContent === 'Differences')
    .map(h => h.nextElementSibling.querySelector('tbody tr').innerText)}))"""


def test_report_page_loads_in_chromium_and_its_videos_play(toy_report, tmp_path):
    if chromium() is None:
        pytest.skip("chromium is not installed: `make browser` installs Debian's package (root, apt-get)")
    store, report = toy_report
    path = H.write_report_html(store, report, tmp_path / "report.html")
    run = load_page(path, VIDEO_STATE)
    ARTIFACT_DIR.mkdir(exist_ok=True)
    (ARTIFACT_DIR / "report_html.png").write_bytes(run.screenshot)
    assert run.errors == []
    videos = run.value["videos"]
    assert len(videos) == 2
    for v in videos:
        assert v["error"] is None and v["duration"] == pytest.approx(6 / 5, abs=0.05) and v["w"] == 64
    assert run.value["tables"] >= 7 and run.value["svgs"] >= 5
    # the differences table as the browser lays it out: its first row, cell by cell
    assert [c.strip() for c in run.value["differences"][0].split("\t")] == [
        "ViPRA-FM − Scratch-FM", "grid", "+5.7", "overlap", "[+0.9, +10.6]", "excludes 0",
    ]  # fmt: skip
    assert run.screenshot[:8] == b"\x89PNG\r\n\x1a\n" and len(run.screenshot) > 20_000


def test_the_tiny_chains_report_page_has_every_stages_curves_and_plays(evaluated, tmp_path):
    """The page of a real report (the tiny chain's ViPRA-FM evaluation): the training logs of the latent action
    model, the tokenizer, pretraining and finetuning, the LAM's code counts, and the montage playing in Chromium."""
    from stages import evaluate

    store, art = evaluated
    rep = build(evaluate.REPORT, C.preset("tiny"), 0, store, {"vipra_fm": art})
    page = H.gather(store, rep)
    assert {c.artifact.split("/")[0] for c in page.curves} == {"latent", "tokenizer", "pretrain", "finetune"}
    assert all(c.used_by == ["ViPRA-FM"] and len(c.rows) > 1 for c in page.curves)
    codes = dict(page.codes)
    assert len(codes) == 1 and sum(next(iter(codes.values()))["counts"]) > 0
    assert list(page.montages) == ["ViPRA-FM"] and page.montages["ViPRA-FM"] == art.file("montage.mp4").read_bytes()
    path = H.write_report_html(store, rep, tmp_path / "report.html")
    if chromium() is None:
        pytest.skip("chromium is not installed: `make browser` installs Debian's package (root, apt-get)")
    run = load_page(path, VIDEO_STATE)
    ARTIFACT_DIR.mkdir(exist_ok=True)
    (ARTIFACT_DIR / "report_html_tiny.png").write_bytes(run.screenshot)
    assert run.errors == []
    (video,) = run.value["videos"]
    max_steps = C.preset("tiny").eval.max_steps
    assert video["error"] is None and video["duration"] == pytest.approx(max_steps / 5, abs=0.05)


def test_the_pipeline_names_the_montages_and_ends_with_the_pages_path(toy_report, tmp_path, monkeypatch, capsys):
    from stages import pipeline

    store, report = toy_report
    monkeypatch.chdir(tmp_path)
    pipeline._print_pages(store, report)
    lines = capsys.readouterr().out.splitlines()
    for role, eval_id in report.inputs.items():
        assert f"montage {role}: {store.find(eval_id).file('montage.mp4')}" in lines
    page = tmp_path / "reports" / report.stage / report.id / "report.html"
    assert lines[-1] == f"open in a browser: {page}" and page.read_text().startswith("<!DOCTYPE html>")
