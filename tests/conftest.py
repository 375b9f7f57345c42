import os

# MJX on this 2-core CPU deadlocks at >= 128 worlds without it (docs/sources.md §5); set before jax loads.
os.environ.setdefault("XLA_FLAGS", "--xla_cpu_enable_concurrency_optimized_scheduler=false")


import pytest  # noqa: E402

# Modules whose tests compile the same closed loop (tests/test_native.py uses tests/test_eval.py's expert shapes):
# on one worker, one after the other, the second finds the program in the compile cache instead of compiling it
# at the same time on the other worker.
SHARED_GROUPS = {"test_eval.py": "expert_loop", "test_native.py": "expert_loop"}


def module_group(filename: str) -> str:
    """The pytest-xdist group of a test without its own `xdist_group` mark: its module's (or a shared one)."""
    return SHARED_GROUPS.get(filename, filename)


def pytest_collection_modifyitems(config, items):
    # `--dist loadgroup` sends every unmarked test to whichever worker is free, so a module-scoped fixture (a
    # compiled env, a built demos artifact) is built once per worker that runs one of its tests. Keep each
    # module's unmarked tests together: the fixture is built once, as with `--dist loadfile`.
    for item in items:
        if item.get_closest_marker("xdist_group") is None:
            item.add_marker(pytest.mark.xdist_group(module_group(item.path.name)))


@pytest.fixture(scope="session")
def collected(tmp_path_factory):
    """The tiny preset's `videos` and `demos` artifacts, built once per test session (what `make data` runs)."""
    from stages import collect
    from vipra_jax.artifacts import Store

    store = tmp_path_factory.mktemp("store")
    assert collect.main(["--preset", "tiny", "--seed", "0", "--store", str(store)]) == 0
    s = Store(store)
    return s, s.latest("videos"), s.latest("demos")


@pytest.fixture(scope="session")
def trained(collected):
    """`make latent` on the tiny store: (store, videos, demos, latent, labels, demo_labels)."""
    from stages import latent

    store, videos, demos = collected
    assert latent.main(["--preset", "tiny", "--seed", "0", "--store", str(store.root)]) == 0
    return store, videos, demos, store.latest("latent"), store.latest("labels"), store.latest("demo_labels")


@pytest.fixture(scope="session")
def tokenized(collected):
    """`make tokenizer` on the tiny store: (store, tokenizer, image_tokens, demo_image_tokens)."""
    from stages import tokenizer

    store, _, _ = collected
    assert tokenizer.main(["--preset", "tiny", "--seed", "0", "--store", str(store.root)]) == 0
    return store, store.latest("tokenizer"), store.latest("image_tokens"), store.latest("demo_image_tokens")


@pytest.fixture(scope="session")
def pretrained(trained, tokenized):
    """`make pretrain` on the tiny store: (store, videos, pretrain)."""
    from stages import pretrain

    store, videos, *_ = trained
    assert pretrain.main(["--preset", "tiny", "--seed", "0", "--store", str(store.root)]) == 0
    return store, videos, store.latest("pretrain")
