"""benchmarks/attention_kernels.py at its tiny CPU size: one run, every row's fields and values sane."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def test_attention_benchmark_runs_tiny_on_a_cpu(tmp_path):
    out = tmp_path / "rows.jsonl"
    env = {**os.environ, "PYTHONPATH": str(ROOT), "JAX_PLATFORMS": "cpu"}
    cmd = [sys.executable, "benchmarks/attention_kernels.py", "--out", str(out)]
    run = subprocess.run(cmd, cwd=ROOT, env=env, capture_output=True, text=True, timeout=600)
    assert run.returncode == 0, run.stderr[-2000:]
    rows = [json.loads(line) for line in out.read_text().splitlines()]
    assert [json.loads(line) for line in run.stdout.splitlines() if line.startswith("{")] == rows  # printed too
    by = {}
    for r in rows:
        assert r["card"] == "cpu" and r["size"] == "tiny" and r["baseline"] == "xla"
        assert r["attention"] in ("xla", "cudnn")
        # without a GPU the cuDNN rows say they ran XLA's path, and why
        assert r["kernel"] == ("xla" if r["attention"] == "xla" else "xla (not a CUDA backend)")
        by.setdefault(r["what"], {})[r["attention"]] = r
    names = {"numerics/causal", "numerics/prefix_causal", "numerics/suffix_vs_cached_prefix", "numerics/padding"}
    assert set(by) == names | {"policy_chunk", "pretrain_step"}
    for name in names:
        for r in by[name].values():
            assert 0 <= r["max_abs_err"] < 0.02 * max(1.0, r["max_abs_ref"])  # bf16 against the float32 formula
        assert by[name]["cudnn"]["max_abs_err"] == by[name]["xla"]["max_abs_err"]  # the same kernel on a CPU
        assert by[name]["cudnn"]["grad_max_abs_err"] == 0.0 and by[name]["xla"]["grad_max_abs"] > 0
    for what in ("policy_chunk", "pretrain_step"):
        xla, cudnn = by[what]["xla"], by[what]["cudnn"]
        assert xla["ratio_vs_baseline"] == 1.0 and 0 < xla["ms"] < 60_000
        assert abs(cudnn["ratio_vs_baseline"] - cudnn["ms"] / xla["ms"]) < 1e-9 and cudnn["ms"] > 0
    p = by["pretrain_step"]["xla"]
    assert p["mfu"] is None and p["batch"] == 2 and p["remat"] == "full"  # no known peak for a CPU
    assert abs(p["tokens_per_s"] - p["batch"] * p["seq_len"] / (p["ms"] / 1e3)) < 1e-6 * p["tokens_per_s"]
    assert p["model_tflops_per_step"] > 0 and abs(p["loss"] - by["pretrain_step"]["cudnn"]["loss"]) < 1e-6
    c = by["policy_chunk"]["xla"]
    assert c["batch"] == 1 and c["action_tokens"] == 14 and c["euler_steps"] == 10 and c["prefix_tokens"] > 0
