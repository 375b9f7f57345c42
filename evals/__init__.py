"""Evaluation: batched closed-loop runs, report tables, videos."""
