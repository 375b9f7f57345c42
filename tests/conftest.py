import os

# MJX on this 2-core CPU deadlocks at >= 128 worlds without it (reference/sim_notes.md §3.2); set before jax loads.
os.environ.setdefault("XLA_FLAGS", "--xla_cpu_enable_concurrency_optimized_scheduler=false")
