"""The package layering: evaluations and benchmarks build and load models through `vipra_jax`, never `stages/`."""

import ast
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def imported_modules(path: Path) -> set[str]:
    mods = set()
    for node in ast.walk(ast.parse(path.read_text(), str(path))):
        if isinstance(node, ast.Import):
            mods |= {a.name for a in node.names}
        elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
            mods.add(node.module)
    return mods


def test_evals_and_benchmarks_import_no_stage():
    files = sorted([*(ROOT / "evals").glob("*.py"), *(ROOT / "benchmarks").glob("*.py")])
    assert len(files) > 10 and ROOT / "evals" / "policy_offline.py" in files
    offenders = {
        str(f.relative_to(ROOT)): sorted(m for m in imported_modules(f) if m == "stages" or m.startswith("stages."))
        for f in files
    }
    assert {f: m for f, m in offenders.items() if m} == {}


def test_the_import_scan_sees_both_import_forms(tmp_path):
    f = tmp_path / "x.py"
    f.write_text("import stages.finetune\nfrom stages import collect\nfrom . import y\nimport numpy as np\n")
    assert imported_modules(f) == {"stages.finetune", "stages", "numpy"}
