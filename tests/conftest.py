import os

# MJX on this 2-core CPU deadlocks at >= 128 worlds without it (docs/sources.md §5); set before jax loads.
os.environ.setdefault("XLA_FLAGS", "--xla_cpu_enable_concurrency_optimized_scheduler=false")


import resource  # noqa: E402
import time  # noqa: E402

import pytest  # noqa: E402

# Modules that read the same session fixture (`expert_episodes`, below): on one worker, it runs once.
SHARED_GROUPS = {"test_eval.py": "expert_loop", "test_native.py": "expert_loop"}

# The groups handed out first (`--no-loadscope-reorder` keeps this order), longest first so that the two workers
# finish together: the tiny chain's root (collect) and its longest reader (eval) lead, because every stage test
# waits on them, then the MJX-heavy modules. Everything else follows in collection order. The seconds (2-core
# machine, `--durations`) are for the order only.
FIRST = (
    "test_collect.py",  # the session store's videos and demos (~25 s with the tiny preset's MuJoCo C physics)
    "test_envs.py",  # MJX programs (~350 s)
    "test_eval_stage.py",  # the rest of the tiny chain, then its evaluation (~135 s)
    "test_replay_demos.py",  # MJX collect and replay, then the native pair (~360 s)
    "expert_loop",  # the shared MJX expert run, the native replay and one-step loops, test_native (~260 s)
    "test_kill_resume.py",  # three tokenizer builds in subprocesses (~140 s)
    "test_brax.py",  # ~140 s
    "test_serving.py",  # the end-to-end test reads the chain's eval (~60 s)
)


def module_group(filename: str) -> str:
    """The pytest-xdist group of a test without its own `xdist_group` mark: its module's (or a shared one)."""
    return SHARED_GROUPS.get(filename, filename)


def _group(item) -> str:
    mark = item.get_closest_marker("xdist_group")
    return mark.args[0] if mark.args else mark.kwargs.get("name", "")


# `make test-fast` leaves out the tests marked `heavy`: those that read the tiny chain or the MJX expert run (the
# session fixtures below, minutes to build), and the modules whose tests compile MJX programs, train models or run
# stages in subprocesses: each a minute or more of XLA compiles on 2 cores (the groups' `[progress]` seconds).
# What is left (~300 tests) takes ~295 CPU-seconds with a cold compile cache (README, "Tests and their times").
HEAVY_FIXTURES = {"collected", "expert_env", "expert_episodes"}
HEAVY_MODULES = {
    # MJX programs
    "test_envs.py",
    "test_replay_demos.py",
    "test_brax.py",
    "test_native.py",
    "test_eval.py",
    "test_frame_fidelity.py",
    # stage builds in subprocesses
    "test_kill_resume.py",
    # model compiles and short trainings (loaded 2-core machine: 70-560 s of wall time each)
    "test_transformer.py",
    "test_policy.py",
    "test_tokenizer.py",
    "test_serving.py",
    "test_video_model.py",
    "test_nsvq.py",
    "test_train.py",
    "test_labelling.py",
}


def is_heavy(filename: str, fixtures) -> bool:
    """Whether a test belongs to the full suite only (not `make test-fast`)."""
    return filename in HEAVY_MODULES or bool(HEAVY_FIXTURES & set(fixtures))


def pytest_collection_modifyitems(config, items):
    # `--dist loadgroup` sends every unmarked test to whichever worker is free, so a module-scoped fixture (a
    # compiled env, a built demos artifact) is built once per worker that runs one of its tests. Keep each
    # module's unmarked tests together: the fixture is built once, as with `--dist loadfile`.
    for item in items:
        if item.get_closest_marker("xdist_group") is None:
            item.add_marker(pytest.mark.xdist_group(module_group(item.path.name)))
        if is_heavy(item.path.name, getattr(item, "fixturenames", ())):
            item.add_marker(pytest.mark.heavy)
    rank = {g: i for i, g in enumerate(FIRST)}
    items.sort(key=lambda item: rank.get(_group(item), len(FIRST)))  # stable: collection order within a rank


# ------------------------------------------------------------------ progress by group
# A full run is 20+ minutes of dots: one line per finished group (its tests, failures, seconds) with the run's
# count and elapsed time, so a reader knows how far it is. Under pytest-xdist the controller prints it: it sees
# every worker's reports, and names each test's group from its file as `module_group` does.
def _cpu_seconds() -> float:
    """CPU time of this process (every thread: XLA compiles on its own) and of its finished subprocesses."""
    own, kids = resource.getrusage(resource.RUSAGE_SELF), resource.getrusage(resource.RUSAGE_CHILDREN)
    return own.ru_utime + own.ru_stime + kids.ru_utime + kids.ru_stime


_CPU_AT_SETUP = pytest.StashKey[float]()


@pytest.hookimpl(hookwrapper=True)
def pytest_runtest_makereport(item, call):
    # a test's CPU seconds, setup (and the fixtures it builds) to teardown, ride on its teardown report: the xdist
    # controller receives them with the report
    if call.when == "setup":
        item.stash[_CPU_AT_SETUP] = _cpu_seconds()
    outcome = yield
    if call.when == "teardown" and _CPU_AT_SETUP in item.stash:
        outcome.get_result().user_properties.append(("cpu_seconds", _cpu_seconds() - item.stash[_CPU_AT_SETUP]))


class Progress:
    def __init__(self) -> None:
        self.total: dict[str, int] = {}  # group -> tests
        self.done: dict[str, int] = {}
        self.cpu: dict[str, float] = {}
        self.failed: dict[str, set[str]] = {}
        self.started: dict[str, float] = {}
        self.t0 = time.monotonic()
        self.config = None  # the process that prints: not an xdist worker

    @staticmethod
    def group(nodeid: str) -> str:
        return module_group(nodeid.split("::", 1)[0].rsplit("/", 1)[-1])

    def collected(self, nodeids) -> None:
        if self.total:  # xdist: every worker collects the same tests; the first one's count is the count
            return
        for i in nodeids:
            g = self.group(i)
            self.total[g] = self.total.get(g, 0) + 1

    def start(self, nodeid: str) -> None:
        self.started.setdefault(self.group(nodeid), time.monotonic())

    def report(self, rep) -> None:
        g = self.group(rep.nodeid)
        if rep.failed:
            self.failed.setdefault(g, set()).add(rep.nodeid)
        if rep.when == "teardown":  # every test's last report, whatever its outcome
            self.done[g] = self.done.get(g, 0) + 1
            self.cpu[g] = self.cpu.get(g, 0.0) + dict(rep.user_properties).get("cpu_seconds", 0.0)
            reporter = self.config and self.config.pluginmanager.get_plugin("terminalreporter")
            if self.done[g] == self.total.get(g) and reporter:
                if reporter._tw.width_of_current_line:  # after a row of dots
                    reporter.write("\n")
                reporter.write_line(self.line(g, time.monotonic()))

    def line(self, g: str, now: float) -> str:
        n, bad = self.total[g], len(self.failed.get(g, ()))
        m, s = divmod(int(now - self.t0), 60)
        finished = sum(1 for k, v in self.total.items() if self.done.get(k) == v)
        return (
            f"[progress] {g}: {n} test{'s' * (n != 1)}"
            + (f", {bad} failed" if bad else "")
            + f" in {now - self.started.get(g, now):.0f}s ({self.cpu.get(g, 0):.0f} CPU-s); "
            f"{sum(self.done.values())}/{sum(self.total.values())} tests, {finished}/{len(self.total)} groups, "
            f"{m}:{s:02d} elapsed, {sum(self.cpu.values()):.0f} CPU-s in tests"
        )


_PROGRESS = Progress()


def pytest_configure(config):
    if not hasattr(config, "workerinput"):
        _PROGRESS.config = config


def pytest_collection_finish(session):
    _PROGRESS.collected(item.nodeid for item in session.items)


def pytest_runtest_logstart(nodeid, location):
    _PROGRESS.start(nodeid)


def pytest_runtest_logreport(report):
    _PROGRESS.report(report)


@pytest.hookimpl(optionalhook=True)
def pytest_xdist_node_collection_finished(node, ids):
    _PROGRESS.collected(ids)


# ------------------------------------------------------------------ the scripted expert through the eval loop
# One compiled MJX run of the expert's grid episodes (no pixels) serves the loop's scoring (tests/test_eval.py), the
# expert's per-task behaviour and the MuJoCo C backend's comparison (tests/test_native.py): both modules share the
# `expert_loop` group, so the run happens once. Spoon grid layout 1, not 0: under these keys 0 is one of the marginal
# spoon grasps that MuJoCo C loses and MJX keeps (benchmarks/RESULTS.md, "Native physics").
EXPERT_EPISODES = ((0, 1), (1, 7), (2, 13), (3, 13))  # (task, grid episode), 60 steps each


@pytest.fixture(scope="session")
def expert_env():
    from vipra_jax.envs.bridge_env import BridgeEnv, EnvConfig

    return BridgeEnv(EnvConfig(image_size=32, render=False))


@pytest.fixture(scope="session")
def expert_episodes(expert_env):
    """(specs, Rollouts) of the scripted expert, one step per policy call, on MJX."""
    from evals.closed_loop import EpisodeSpec, ExpertPolicy, LoopConfig, evaluate
    from vipra_jax.envs import tasks as T

    specs = [EpisodeSpec(t, T.GRID, e, 0, 60) for t, e in EXPERT_EPISODES]
    loop = LoopConfig(execute=1, segment=60)
    return specs, evaluate(expert_env, ExpertPolicy(expert_env), specs, seed=0, num_envs=len(specs), loop=loop)


# ------------------------------------------------------------------ the tiny chain, one store for the whole run
# Every stage test reads the same tiny chain. It is built once per run, not once per worker: the store lives in the
# run's temporary directory, which the pytest-xdist workers share, and the store's per-artifact lock makes a second
# worker that needs an artifact under construction wait for it and then reuse it. Fixtures name every input
# explicitly (never "the latest"): tests on the other worker add variants (an AR policy) to the same store.

TINY_SEED = 0


def _tiny():
    from vipra_jax import config as C

    return C.preset("tiny")


def _build(stage, store, **inputs):
    from stages.runner import build

    return build(stage, _tiny(), TINY_SEED, store, inputs)


@pytest.fixture(scope="session")
def session_store(tmp_path_factory):
    """The run's shared artifact store (one per pytest run; every xdist worker opens the same directory)."""
    from vipra_jax.artifacts import Store

    base = tmp_path_factory.getbasetemp()
    # under xdist a worker's basetemp is <the run's basetemp>/popen-gwN: the run's is the shared parent
    root = (base.parent if os.environ.get("PYTEST_XDIST_WORKER") else base) / "session-store"
    root.mkdir(exist_ok=True)
    return Store(root)


@pytest.fixture(scope="session")
def collected(session_store):
    """The tiny preset's `videos` and `demos` artifacts (what `make data` builds): (store, videos, demos)."""
    from stages import collect

    return session_store, _build(collect.VIDEOS, session_store), _build(collect.DEMOS, session_store)


@pytest.fixture(scope="session")
def trained(collected):
    """`make latent` on the tiny store: (store, videos, demos, latent, labels, demo_labels)."""
    from stages import latent

    store, videos, demos = collected
    lam = _build(latent.LATENT, store, videos=videos)
    labels = _build(latent.LABELS, store, lam=lam, videos=videos)
    return store, videos, demos, lam, labels, _build(latent.DEMO_LABELS, store, lam=lam, demos=demos)


@pytest.fixture(scope="session")
def tokenized(collected):
    """`make tokenizer` on the tiny store: (store, tokenizer, image_tokens, demo_image_tokens)."""
    from stages import tokenizer

    store, videos, demos = collected
    tok = _build(tokenizer.TOKENIZER, store, videos=videos)
    image_tokens = _build(tokenizer.IMAGE_TOKENS, store, tokenizer=tok, videos=videos)
    return store, tok, image_tokens, _build(tokenizer.DEMO_IMAGE_TOKENS, store, tokenizer=tok, demos=demos)


@pytest.fixture(scope="session")
def pretrained(trained, tokenized):
    """`make pretrain` on the tiny store: (store, videos, pretrain)."""
    from stages import pretrain

    store, videos, _, _, labels, _ = trained
    _, tok, image_tokens, _ = tokenized
    pre = _build(pretrain.PRETRAIN, store, videos=videos, labels=labels, image_tokens=image_tokens, tokenizer=tok)
    return store, videos, pre


@pytest.fixture(scope="session")
def finetuned(pretrained, tokenized, collected):
    """The tiny ViPRA-FM policy (`make finetune`): (store, finetune)."""
    from stages import finetune

    store, _, pre = pretrained
    _, tok, _, demo_tokens = tokenized
    _, _, demos = collected
    policy = _build(finetune.FINETUNE, store, pretrain=pre, demos=demos, demo_image_tokens=demo_tokens, tokenizer=tok)
    return store, policy


@pytest.fixture(scope="session")
def evaluated(finetuned):
    """`make eval` on the tiny store: (store, eval), the ViPRA-FM policy's closed-loop evaluation."""
    from stages import evaluate

    store, policy = finetuned
    return store, _build(evaluate.EVAL, store, policy=policy)
