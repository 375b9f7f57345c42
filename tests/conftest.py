import os

# MJX on this 2-core CPU deadlocks at >= 128 worlds without it (reference/sim_notes.md §3.2); set before jax loads.
os.environ.setdefault("XLA_FLAGS", "--xla_cpu_enable_concurrency_optimized_scheduler=false")


import pytest  # noqa: E402


@pytest.fixture(scope="session")
def collected(tmp_path_factory):
    """The tiny preset's `videos` and `demos` artifacts, built once per test session (what `make data` runs)."""
    from stages import collect
    from vipra_jax.artifacts import Store

    store = tmp_path_factory.mktemp("store")
    assert collect.main(["--preset", "tiny", "--seed", "0", "--store", str(store)]) == 0
    s = Store(store)
    return s, s.latest("videos"), s.latest("demos")
