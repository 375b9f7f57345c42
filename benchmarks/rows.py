"""Benchmark output: one JSON row per measurement, printed and (with --out) appended to a JSONL file."""

from __future__ import annotations

import json


def emit(row: dict, out: str | None) -> None:
    print(json.dumps(row))
    if out:
        with open(out, "a") as f:
            f.write(json.dumps(row) + "\n")
