"""Metric logs: one JSON line per logged step (deterministic: no wall-clock fields) and TensorBoard event files."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np


def _scalar(v) -> float:
    return float(np.asarray(v))


class MetricLogger:
    def __init__(self, jsonl: str | Path, tensorboard_dir: str | Path | None = None):
        self.jsonl = Path(jsonl)
        self.jsonl.parent.mkdir(parents=True, exist_ok=True)
        self._tb = None
        if tensorboard_dir is not None:
            from tensorboardX import SummaryWriter  # noqa: PLC0415

            self._tb = SummaryWriter(str(tensorboard_dir))

    def log(self, step: int, metrics: dict, timing: dict | None = None) -> dict:
        """Append `metrics` at `step` to the JSONL; `timing` (steps/s, ...) goes to TensorBoard only."""
        row = {"step": int(step), **{k: _scalar(v) for k, v in sorted(metrics.items())}}
        row = {k: (v if not isinstance(v, float) or math.isfinite(v) else str(v)) for k, v in row.items()}
        with open(self.jsonl, "a") as f:
            f.write(json.dumps(row) + "\n")
        if self._tb is not None:
            for k, v in {**metrics, **(timing or {})}.items():
                self._tb.add_scalar(k, _scalar(v), int(step))
        return row

    def truncate_after(self, step: int) -> None:
        """Drop rows past `step` (a resumed run re-logs them, so the file reads as one uninterrupted run)."""
        if not self.jsonl.exists():
            return
        rows = []
        for line in self.jsonl.read_text().splitlines():
            try:
                row = json.loads(line)
            except json.JSONDecodeError:  # a write torn by a kill: it and anything after it are logged again
                break
            if isinstance(row, dict) and isinstance(row.get("step"), int) and row["step"] <= step:
                rows.append(line)
        self.jsonl.write_text("".join(r + "\n" for r in rows))

    def close(self) -> None:
        if self._tb is not None:
            self._tb.close()
