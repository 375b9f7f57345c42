"""The package layering (docs/architecture.md): every import of every module of `vipra_jax/`, `stages/`, `evals/`
and `benchmarks/` goes to its own layer or one its row of the doc's table allows; evaluations and benchmarks build
and load models through `vipra_jax`, never `stages/`."""

import ast
import re
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ("vipra_jax", "stages", "evals", "benchmarks")
# Modules of `vipra_jax/` itself (not in a sub-package) and their layer; a new one must be placed here.
TOP_MODULES = {
    "vipra_jax": "root",
    "vipra_jax.warp_notice": "root",
    "vipra_jax.weights": "root",
    "vipra_jax.fields": "fields",
    "vipra_jax.architecture": "fields",
    "vipra_jax.config": "config",
    "vipra_jax.config_cli": "config",
    "vipra_jax.presets": "config",
    "vipra_jax.artifacts": "store",
    "vipra_jax.code_version": "store",
    "vipra_jax.store_env": "store",
    "vipra_jax.bundle": "store",
}
SUBPACKAGES = ("registry", "models", "envs", "data", "train", "policy", "serving", "loaders")
LAYER_ROW = re.compile(r"^\|\s*`(\w+)`\s*\|.*\|\s*([^|]*?)\s*\|\s*$")


def imported_modules(path: Path) -> set[str]:
    mods = set()
    for node in ast.walk(ast.parse(path.read_text(), str(path))):
        if isinstance(node, ast.Import):
            mods |= {a.name for a in node.names}
        elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
            mods.add(node.module)
    return mods


def allowed_imports(doc: Path) -> dict[str, set[str]]:
    """The table of docs/architecture.md, "The layers": layer -> the layers it may import (besides its own)."""
    table = doc.read_text().split("## The layers", 1)[1].split("\n## ", 1)[0]
    out = {}
    for line in table.splitlines():
        m = LAYER_ROW.match(line)
        if m:
            out[m.group(1)] = set(re.findall(r"`(\w+)`", m.group(2)))
    return out


def module_name(root: Path, path: Path) -> str:
    parts = list(path.relative_to(root).with_suffix("").parts)
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def layer_of(module: str) -> str | None:
    """The layer of a project module (None: a third-party one); a `vipra_jax` module outside the table raises."""
    parts = module.split(".")
    if parts[0] in ("stages", "evals", "benchmarks"):
        return parts[0]
    if parts[0] != "vipra_jax":
        return None
    if len(parts) > 1 and parts[1] in SUBPACKAGES:
        return parts[1]
    top = ".".join(parts[:2])
    if top not in TOP_MODULES:
        raise KeyError(f"{top}: a vipra_jax module in no layer; place it in TOP_MODULES and docs/architecture.md")
    return TOP_MODULES[top]


def _targets(root: Path, path: Path, node: ast.Import | ast.ImportFrom) -> list[str]:
    """The project modules one import statement loads (absolute names; `from pkg import mod` is `pkg.mod`)."""
    if isinstance(node, ast.Import):
        names = [a.name for a in node.names]
    else:
        base = node.module or ""
        if node.level:  # relative: from the importing module's package
            pkg = module_name(root, path).split(".")
            pkg = pkg if path.name == "__init__.py" else pkg[:-1]
            base = ".".join(pkg[: len(pkg) - node.level + 1] + ([base] if base else []))
        names = []
        for a in node.names:
            sub = f"{base}.{a.name}"
            as_path = root / Path(*sub.split("."))
            names.append(sub if as_path.with_suffix(".py").is_file() or as_path.is_dir() else base)
    if path.parent == root / "benchmarks":  # the scripts import each other by bare name (their directory on sys.path)
        names = [f"benchmarks.{n}" if (root / "benchmarks" / f"{n.split('.')[0]}.py").is_file() else n for n in names]
    return names


def layering_violations(root: Path, allowed: dict[str, set[str]]) -> list[str]:
    """One line per import that goes to a layer its module may not import: `file:line: layer imports module (layer)`."""
    bad = []
    for pkg in PACKAGES:
        for path in sorted((root / pkg).rglob("*.py")):
            own = layer_of(module_name(root, path))
            for node in ast.walk(ast.parse(path.read_text(), str(path))):
                if not isinstance(node, ast.Import | ast.ImportFrom):
                    continue
                for target in _targets(root, path, node):
                    layer = layer_of(target)
                    if layer is not None and layer != own and layer not in allowed[own]:
                        where, may = f"{path.relative_to(root)}:{node.lineno}", sorted(allowed[own])
                        bad.append(f"{where}: {own} imports {target} ({layer}); {own} may import {may}")
    return bad


def test_the_layer_table_names_every_layer_once():
    allowed = allowed_imports(ROOT / "docs" / "architecture.md")
    layers = {"root", "fields", "config", "store", *SUBPACKAGES, "stages", "evals", "benchmarks"}
    assert set(allowed) == layers
    assert all(deps <= layers for deps in allowed.values())
    assert allowed["registry"] == allowed["fields"] == {"root"} and allowed["models"] == {"root", "fields"}
    assert allowed["policy"] == {"root", "models"}
    assert allowed["envs"] == {"root", "registry"} and "registry" in allowed["config"] & allowed["store"]
    assert "stages" not in allowed["evals"] | allowed["benchmarks"]


def test_every_import_follows_the_layers():
    allowed = allowed_imports(ROOT / "docs" / "architecture.md")
    files = [p for pkg in PACKAGES for p in (ROOT / pkg).rglob("*.py")]
    assert len(files) > 120 and ROOT / "vipra_jax" / "models" / "fm_head.py" in files
    assert layering_violations(ROOT, allowed) == []


def _tree(root: Path, files: dict[str, str]) -> None:
    for pkg in PACKAGES:
        (root / pkg).mkdir(parents=True, exist_ok=True)
    for rel, text in files.items():
        (root / rel).parent.mkdir(parents=True, exist_ok=True)
        (root / rel).write_text(text)


def test_the_check_fails_on_an_upward_import(tmp_path):
    """A model that reads the config (in a function, through `from vipra_jax import config`), a policy that reaches
    into the loaders (relative import) and an evaluation that imports a stage are each named; the imports the table
    allows pass."""
    allowed = allowed_imports(ROOT / "docs" / "architecture.md")
    _tree(
        tmp_path,
        {
            "vipra_jax/__init__.py": "from vipra_jax import warp_notice\n",
            "vipra_jax/warp_notice.py": "",
            "vipra_jax/config.py": "import numpy\n",
            "vipra_jax/models/__init__.py": "",
            "vipra_jax/models/net.py": "import jax\n\n\ndef f():\n    from vipra_jax import config\n",
            "vipra_jax/models/ok.py": "from vipra_jax.models import net\nimport vipra_jax\n",
            "vipra_jax/loaders/__init__.py": "",
            "vipra_jax/loaders/net.py": "from vipra_jax.config import Config\nfrom vipra_jax.models.net import f\n",
            "vipra_jax/policy/__init__.py": "",
            "vipra_jax/policy/policy.py": "from ..loaders import net\n",
            "evals/loop.py": "import vipra_jax.loaders.net\nimport stages.finetune\n",
            "stages/finetune.py": "from evals import loop\n",
            "benchmarks/rows.py": "",
            "benchmarks/speed.py": "import rows\nfrom evals.loop import x\n",
        },
    )
    bad = layering_violations(tmp_path, allowed)
    assert [b.split(";")[0] for b in bad] == [
        "vipra_jax/models/net.py:5: models imports vipra_jax.config (config)",
        "vipra_jax/policy/policy.py:1: policy imports vipra_jax.loaders.net (loaders)",
        "evals/loop.py:2: evals imports stages.finetune (stages)",
    ]


def test_a_module_outside_the_table_is_refused(tmp_path):
    allowed = allowed_imports(ROOT / "docs" / "architecture.md")
    _tree(tmp_path, {"vipra_jax/extra.py": "", "stages/x.py": "import vipra_jax.extra\n"})
    with pytest.raises(KeyError, match="vipra_jax.extra: a vipra_jax module in no layer"):
        layering_violations(tmp_path, allowed)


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
