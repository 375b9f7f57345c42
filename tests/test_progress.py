"""The suite's progress lines (tests/conftest.py): one per finished group, with counts, failures and times."""

from types import SimpleNamespace

from conftest import Progress


class _Reporter:
    def __init__(self):
        self.lines, self._tw = [], SimpleNamespace(width_of_current_line=0)

    def write_line(self, line):
        self.lines.append(line)

    def write(self, text):
        self.lines.append(text)


def _rep(nodeid, when, failed=False, cpu=None):
    props = [("cpu_seconds", cpu)] if cpu is not None else []
    return SimpleNamespace(nodeid=nodeid, when=when, failed=failed, user_properties=props)


def test_a_group_gets_its_line_when_its_last_test_ends():
    p = Progress()
    reporter = _Reporter()
    p.config = SimpleNamespace(pluginmanager=SimpleNamespace(get_plugin=lambda name: reporter))
    ids = ["tests/test_a.py::x", "tests/test_a.py::y", "tests/test_eval.py::z", "tests/test_native.py::w"]
    p.collected(ids)
    p.collected(ids[:1])  # a second xdist worker's collection does not count twice
    assert p.total == {"test_a.py": 2, "expert_loop": 2}  # the shared group of test_eval and test_native
    for i in ids[:2]:
        p.start(i)
        p.report(_rep(i, "setup"))
        p.report(_rep(i, "call", failed=i.endswith("y")))
        p.report(_rep(i, "teardown", failed=i.endswith("y"), cpu=1.5))  # a failing teardown: still one failure
    (line,) = reporter.lines
    assert line.startswith("[progress] test_a.py: 2 tests, 1 failed in ")
    assert "(3 CPU-s); 2/4 tests, 1/2 groups, 0:00 elapsed, 3 CPU-s in tests" in line
    p.report(_rep(ids[2], "teardown", cpu=0.25))
    assert len(reporter.lines) == 1  # expert_loop has one test left
    p.report(_rep(ids[3], "teardown", cpu=0.25))
    assert reporter.lines[-1].startswith("[progress] expert_loop: 2 tests in ")
    assert reporter.lines[-1].endswith("4/4 tests, 2/2 groups, 0:00 elapsed, 4 CPU-s in tests")
