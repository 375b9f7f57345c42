"""MJX's Warp implementation on the project's scene (`benchmarks/native_consistency.py --backend warp`): the scripted
expert's MJX run replayed open loop through the env on MuJoCo Warp (`physics.backend warp`) stays on the MJX-JAX
trajectory. Needs `warp-lang` (`pip install -e '.[warp]'`; it runs on CPU as on a CUDA GPU); without it the test skips
with one line."""

from __future__ import annotations

import importlib.util
import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[1]
pytestmark = [
    pytest.mark.slow,
    pytest.mark.skipif(
        importlib.util.find_spec("warp") is None,
        reason="warp-lang is not installed (pip install -e '.[warp]'): MJX's Warp implementation cannot run",
    ),
]


def _run(*args: str) -> None:
    env = {**os.environ, "XLA_FLAGS": "--xla_cpu_enable_concurrency_optimized_scheduler=false"}
    cmd = [sys.executable, "benchmarks/native_consistency.py", "--episodes", "1", "--steps", "4", *args]
    subprocess.run(cmd, cwd=ROOT, env=env, check=True, timeout=1200, capture_output=True)


def test_warp_replays_the_mjx_trajectory_within_a_millimetre(tmp_path):
    saved, rows = tmp_path / "mjx.npz", tmp_path / "rows.jsonl"
    _run("--save", str(saved))
    _run("--backend", "warp", "--actions", str(saved), "--out", str(rows))
    got = [json.loads(x) for x in rows.read_text().splitlines()]
    assert [r["step"] for r in got] == [0, 1, 2, 3, 4] and all(r["run"].startswith("warp") for r in got)
    assert got[0]["tcp_mm_max"] < 1e-2 and got[0]["source_mm_max"] < 1e-2  # the same reset
    for r in got:
        assert len(r["tcp_mm_by_task"]) == 4 and r["grasp_agree"] == 1.0  # nothing grasped yet, in either
        assert r["tcp_mm_max"] < 0.5 and r["source_mm_max"] < 1.0 and r["target_mm_max"] < 1.0, r
    # the replay moved the arm: the comparison is of a trajectory, not of a resting scene
    ref = np.load(saved)
    assert float(abs(ref["tcp"][-1] - ref["tcp"][0]).max()) > 5e-3
