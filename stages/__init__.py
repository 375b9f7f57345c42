"""Pipeline stages: one module per stage, each a pure `run(cfg, inputs, seed) -> Payload` plus a thin CLI."""

import os

# MJX on a CPU deadlocks for batches of >= 128 worlds (and collect's batches hung here) without this flag
# (docs/sources.md §5). It must be set before jax loads, so `python -m stages.<stage>` gets it here.
_CPU_SCHEDULER_FLAG = "--xla_cpu_enable_concurrency_optimized_scheduler=false"
if _CPU_SCHEDULER_FLAG.split("=")[0] not in os.environ.get("XLA_FLAGS", ""):
    os.environ["XLA_FLAGS"] = f"{os.environ.get('XLA_FLAGS', '')} {_CPU_SCHEDULER_FLAG}".strip()
