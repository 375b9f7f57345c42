"""The code a stage runs, as a version in its artifact ids (docs/code_version.md).

A stage's code is the module that defines its `run` plus every module of the project's packages (`vipra_jax`,
`stages`, `evals`) that it imports, directly or through another one, found statically: every `import` statement
in the file counts, also those inside functions, and importing `a.b.c` counts `a` and `a.b` too (their
`__init__` runs). Each module is hashed by its syntax tree without docstrings, so comments, docstrings and
formatting never change a version and any other edit does. Modules are named by their dotted names, not paths, so
the version does not depend on where the checkout or install lives; only `.py` sources are read (no `__pycache__`).
`vipra_jax.config` and `vipra_jax.presets` are left out: they are the config schema and the presets, data whose
effect on a build is the config values, which the artifact id already holds (a test keeps them free of behaviour).
"""

from __future__ import annotations

import ast
import hashlib
import json
import sys
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

# Bump when the normalisation below changes: every code version (and artifact id) then changes with it.
NORMALISER = 1
PACKAGES = ("vipra_jax", "stages", "evals")
# Modules that hold only config data: their content reaches a payload only as config values, already in the id.
CONFIG_MODULES = frozenset({"vipra_jax.config", "vipra_jax.presets"})
ROOT = Path(__file__).resolve().parent.parent  # the directory holding the packages (checkout or site-packages)
VERSION_LEN = 16


class CodeVersionError(ValueError):
    """A module whose code cannot be found or read; the message names it."""


def _canonical(obj: Any) -> str:
    return json.dumps(obj, sort_keys=True, separators=(",", ":"), ensure_ascii=True, allow_nan=False)


@dataclass(frozen=True)
class CodeVersion:
    """The code of one module's closure: each module's normalised source hash, and one version over them."""

    module: str  # the module that defines the stage's `run`
    modules: Mapping[str, str]  # dotted module name -> sha256 of its normalised source

    @property
    def version(self) -> str:
        recipe = {"normaliser": NORMALISER, "modules": dict(self.modules)}
        return hashlib.sha256(_canonical(recipe).encode()).hexdigest()[:VERSION_LEN]

    def record(self) -> dict[str, Any]:
        """What a manifest keeps: enough to say later which modules changed."""
        return {"version": self.version, "module": self.module, "modules": dict(sorted(self.modules.items()))}

    @classmethod
    def from_record(cls, record: Mapping[str, Any]) -> CodeVersion:
        for key in ("version", "module", "modules"):
            if key not in record:
                raise CodeVersionError(f"code record: missing field {key!r}")
        code = cls(record["module"], dict(record["modules"]))
        if code.version != record["version"]:
            raise CodeVersionError(f"code record: its modules hash to {code.version}, not {record['version']}")
        return code


def changed(old: CodeVersion, new: CodeVersion) -> list[str]:
    """The modules whose code differs between two versions: edited, added (+) or no longer imported (-)."""
    out = [m for m in sorted(set(old.modules) & set(new.modules)) if old.modules[m] != new.modules[m]]
    out += [f"+{m}" for m in sorted(set(new.modules) - set(old.modules))]
    return out + [f"-{m}" for m in sorted(set(old.modules) - set(new.modules))]


# ---------------------------------------------------------------------------------------------- normalisation
_WITH_DOCSTRING = (ast.Module, ast.ClassDef, ast.FunctionDef, ast.AsyncFunctionDef)


def _leaf(value: Any) -> Any:
    # Typed, so 1, 1.0, True and "1" differ; repr keeps -0.0 and floats exact.
    if isinstance(value, str):
        return ["str", value]
    if isinstance(value, bytes):
        return ["bytes", value.hex()]
    if value is None or value is Ellipsis or isinstance(value, bool | int | float | complex):
        return [type(value).__name__, repr(value)]
    raise CodeVersionError(f"unexpected constant of type {type(value).__name__} in a syntax tree")


def _is_docstring(stmt: ast.stmt) -> bool:
    return isinstance(stmt, ast.Expr) and isinstance(stmt.value, ast.Constant) and isinstance(stmt.value.value, str)


def _tree(node: Any, imports: list[ast.Import | ast.ImportFrom]) -> Any:
    """A node as nested lists of its type and fields, without positions or docstrings, collecting the import
    statements on the way. Fields that are None or empty are left out, so a Python that adds an optional field
    (3.12's `type_params`) gives the same tree for the same code."""
    if isinstance(node, list):
        return [_tree(v, imports) for v in node]
    if not isinstance(node, ast.AST):
        return _leaf(node)
    if isinstance(node, ast.Constant):  # `kind` (a u"" prefix) is left out: u"x" is "x"
        return ["Constant", _leaf(node.value)]
    if isinstance(node, ast.Import | ast.ImportFrom):
        imports.append(node)
    out: list[Any] = [type(node).__name__]
    for name, value in ast.iter_fields(node):
        if name == "body" and isinstance(node, _WITH_DOCSTRING) and value and _is_docstring(value[0]):
            value = value[1:]
        if value is None or (isinstance(value, list) and not value):
            continue
        out.append([name, _tree(value, imports)])
    return out


def _parse_source(source: str | bytes, name: str) -> tuple[str, list[ast.Import | ast.ImportFrom]]:
    try:
        tree = ast.parse(source, filename=name)
    except SyntaxError as e:
        raise CodeVersionError(f"{name}: cannot be parsed ({e.msg}, line {e.lineno})") from None
    imports: list[ast.Import | ast.ImportFrom] = []
    digest = hashlib.sha256(_canonical(_tree(tree, imports)).encode()).hexdigest()
    return digest, imports


def normalised_hash(source: str | bytes, name: str = "<source>") -> str:
    """sha256 of the source's syntax tree without docstrings: blind to comments, docstrings and formatting."""
    return _parse_source(source, name)[0]


# ---------------------------------------------------------------------------------------------- the import closure
def module_file(module: str, root: Path = ROOT) -> Path | None:
    """The source file of a package module under `root` (`a/b.py` or `a/b/__init__.py`), or None."""
    if module.split(".")[0] not in PACKAGES:
        return None
    base = root.joinpath(*module.split("."))
    for path in (base.with_suffix(".py"), base / "__init__.py"):
        if path.is_file():
            return path
    return None


def _import_names(statements: list[ast.Import | ast.ImportFrom], module: str, is_package: bool):
    """What a file's import statements name in the packages: modules it surely imports, and `pkg.name` of each
    `from pkg import name`, a submodule only if such a file exists."""
    sure: set[str] = set()
    maybe: set[str] = set()
    package = module if is_package else module.rpartition(".")[0]
    for node in statements:
        if isinstance(node, ast.Import):
            sure.update(a.name for a in node.names)
            continue
        if node.level:  # relative: level 1 is this package, 2 its parent, ...
            parts = package.split(".")[: len(package.split(".")) - node.level + 1]
            base = ".".join([*parts, *([node.module] if node.module else [])])
        else:
            base = node.module or ""
        sure.add(base)
        maybe.update(f"{base}.{a.name}" for a in node.names)
    keep = lambda names: frozenset(n for n in names if n.split(".")[0] in PACKAGES)  # noqa: E731
    return keep(sure), keep(maybe)


def _imported(sure: frozenset[str], maybe: frozenset[str], root: Path) -> set[str]:
    """The package modules under `root` that a file imports, with the parent packages each import runs."""
    out = set()
    for name in sure | {m for m in maybe if module_file(m, root)}:
        parts = name.split(".")
        out.update(".".join(parts[:i]) for i in range(1, len(parts) + 1))
    return {m for m in out if module_file(m, root)}


# (module, sha256 of its bytes, is a package) -> (normalised hash, imported names): each content is parsed once
_PARSED: dict[tuple[str, str, bool], tuple[str, frozenset[str], frozenset[str]]] = {}


def _parse(module: str, path: Path, root: Path) -> tuple[str, set[str]]:
    try:
        data = path.read_bytes()
    except OSError as e:
        raise CodeVersionError(f"{module}: cannot read {path} ({e.strerror})") from None
    key = (module, hashlib.sha256(data).hexdigest(), path.name == "__init__.py")
    if key not in _PARSED:
        digest, statements = _parse_source(data, str(path))
        _PARSED[key] = (digest, *_import_names(statements, module, key[2]))
    digest, sure, maybe = _PARSED[key]
    return digest, _imported(sure, maybe, root)


def code_version(module: str, *, root: Path = ROOT, file: Path | None = None) -> CodeVersion:
    """The code version of `module` and the package modules it imports, transitively.

    `file` is the module's source when it lies outside the packages (a test's stage); imports are followed only
    into the packages under `root`.
    """
    entry = file if file is not None else module_file(module, root)
    if entry is None:
        raise CodeVersionError(f"{module}: no source file under {root} for packages {', '.join(PACKAGES)}")
    hashes: dict[str, str] = {}
    seen: set[str] = set()
    todo: list[tuple[str, Path]] = [(module, Path(entry))]
    while todo:
        name, path = todo.pop()
        if name in seen:
            continue
        seen.add(name)
        digest, imports = _parse(name, path, root)
        if name not in CONFIG_MODULES:
            hashes[name] = digest
        for m in sorted(imports - seen):
            todo.append((m, module_file(m, root) or Path(m)))  # `_imported` keeps only modules with a file
    return CodeVersion(module, hashes)


def module_name(module: str) -> str:
    """The importable name of a loaded module; `python -m stages.latent` runs it as `__main__`."""
    if module == "__main__":
        spec = getattr(sys.modules.get("__main__"), "__spec__", None)
        if spec is not None and spec.name:
            return spec.name
    return module


def of_module(module: str) -> CodeVersion:
    """The code version of a loaded or loadable module (its source read now), by its (possibly __main__) name."""
    name = module_name(module)
    if module_file(name) is not None:
        return code_version(name)
    loaded = sys.modules.get(module) or sys.modules.get(name)
    src = getattr(loaded, "__file__", None)
    if src is None or not src.endswith(".py"):
        raise CodeVersionError(f"{module}: not a module of {', '.join(PACKAGES)} and no loaded source file")
    return code_version(name, file=Path(src))


def current(module: str) -> CodeVersion | None:
    """Today's code version of a module named in a manifest, or None when its source cannot be found."""
    try:
        return of_module(module)
    except CodeVersionError:
        return None
