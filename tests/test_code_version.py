"""Code versions: what counts as a code change, which stages' ids it reaches, and that it is deterministic."""

import ast
import dataclasses
import importlib.util
import json
import os
import shutil
import subprocess
import sys
import types
import typing
from pathlib import Path

import pytest

from stages import collect, evaluate, finetune, latent, pipeline, pretrain, tokenizer
from vipra_jax import code_version as cv
from vipra_jax import config as C
from vipra_jax.artifacts import Artifact, artifact_id
from vipra_jax.code_version import CodeVersion, CodeVersionError, normalised_hash

STAGE_MODULES = ("stages.collect", "stages.latent", "stages.tokenizer", "stages.pretrain", "stages.finetune")
STAGE_MODULES += ("stages.evaluate", "stages.ingest")

SNIPPET = '''"""Module docstring."""
import math


def f(x, y=1.0):
    """Docstring."""
    # a comment
    return math.sqrt(x) + y
'''


def test_comments_docstrings_and_formatting_do_not_count_and_code_does():
    base = normalised_hash(SNIPPET)
    reformatted = "import math\ndef f(x,y=1.0):\n    return (math.sqrt(x)\n            + y)  # why\n"
    assert normalised_hash(reformatted) == base
    assert normalised_hash(SNIPPET.replace("Docstring.", "Another docstring.")) == base
    assert normalised_hash(SNIPPET.replace('"""Docstring."""', "'''Docstring.'''")) == base
    assert normalised_hash(SNIPPET.replace("sqrt(x)", "sqrt(x, )")) == base  # a trailing comma is formatting
    for edit in [("y=1.0", "y=1"), ("y=1.0", "y=-0.0"), ("sqrt", "exp"), (") + y", ") - y"), ("(x)", "((x,))")]:
        assert normalised_hash(SNIPPET.replace(*edit)) != base, edit
    # A string that is not the first statement is code, not a docstring.
    assert normalised_hash(SNIPPET.replace("    # a comment\n", '    "not a docstring"\n')) != base
    with pytest.raises(CodeVersionError, match="<source>: cannot be parsed"):
        normalised_hash("def f(:\n")


def test_the_normalisation_is_pinned():
    # Changing the normalisation changes every artifact id: it must come with a NORMALISER bump (and this value).
    assert cv.NORMALISER == 1
    assert normalised_hash(SNIPPET) == "5a4a331ec27bc7530f19512c506c1cd4992f4425ad41cd47f20f12d90a9f0c7c"


def test_the_closure_follows_imports_into_the_packages_only():
    lat = latent.LATENT.code
    assert lat.module == "stages.latent" and lat == latent.LABELS.code == latent.DEMO_LABELS.code
    for m in ("stages", "stages.latent", "stages.runner", "vipra_jax", "vipra_jax.models.lam", "vipra_jax.artifacts"):
        assert m in lat.modules, m
    assert "vipra_jax.models.lam" not in collect.VIDEOS.code.modules  # collect does not import the LAM
    assert "evals.scoring" in evaluate.EVAL.code.modules and "evals.scoring" not in finetune.FINETUNE.code.modules
    assert not any(m.split(".")[0] not in cv.PACKAGES for m in evaluate.EVAL.code.modules)  # no jax, no numpy
    assert "vipra_jax.config" not in lat.modules  # config is data: it is in the id as config values
    assert "vipra_jax.presets" not in lat.modules and "vipra_jax.presets" in cv.CONFIG_MODULES
    assert all(len(h) == 64 for h in lat.modules.values()) and len(lat.version) == 16


def _config_classes(cls: type) -> set[type]:
    """`cls` and every config class nested in it (sections, their model/optim/run/runtime parts), with bases."""
    out = {c for c in cls.__mro__ if c is not object}
    for tp in typing.get_type_hints(cls).values():
        if isinstance(tp, type) and dataclasses.is_dataclass(tp):
            out |= _config_classes(tp)
    return out


def test_config_sections_hold_data_only():
    # vipra_jax.config and vipra_jax.presets are left out of code versions because they only hold values (hashed
    # as the config); a method or property of a config class, or a preset that computed instead of listing values,
    # would be behaviour that changes payloads without changing ids.
    classes = sorted(_config_classes(C.Config), key=lambda c: c.__name__)
    assert {C.LatentModelConfig, C.OptimConfig, C.RunConfig, C.CorpusRuntime, C.Runtime} <= set(classes)
    behaviour = [
        f"{cls.__name__}.{name}"
        for cls in classes
        for name, value in vars(cls).items()
        if not name.startswith("__") and (callable(value) or isinstance(value, property | classmethod | staticmethod))
    ]
    assert behaviour == [], (
        f"{behaviour}: config sections carry behaviour; move it out of vipra_jax.config or remove vipra_jax.config "
        "from code_version.CONFIG_MODULES so its source counts"
    )


def test_presets_are_literal_values():
    # vipra_jax.presets is left out of code versions too: each preset must be the defaults plus literal keys, so
    # what it contributes to a build is exactly the config values in the id.
    tree = ast.parse((cv.ROOT / "vipra_jax" / "presets.py").read_text())
    found = []
    for node in tree.body:
        if not isinstance(node, ast.FunctionDef) or node.name.startswith("_"):
            continue
        body = [b for b in node.body if not (isinstance(b, ast.Expr) and isinstance(b.value, ast.Constant))]
        assert len(body) == 1 and isinstance(body[0], ast.Return), f"presets.{node.name}: more than one return"
        call = body[0].value
        assert isinstance(call, ast.Call) and getattr(call.func, "id", None) == "_preset", node.name
        name, keys = (ast.literal_eval(a) for a in call.args)  # raises unless both are literals
        assert name == node.name and all(k.count(".") >= 1 for k in keys), node.name
        found.append(node.name)
    from vipra_jax import presets

    assert sorted(found) == sorted(presets.PRESETS) == ["cpu", "paper", "small", "tiny"]
    assert all(presets.PRESETS[n].__name__ == n for n in found)


def _copy_packages(dest: Path) -> Path:
    for pkg in cv.PACKAGES:
        shutil.copytree(cv.ROOT / pkg, dest / pkg, ignore=shutil.ignore_patterns("__pycache__", "*.pyc"))
    return dest


def _edit(path: Path, old: str, new: str) -> None:
    text = path.read_text()
    assert old in text
    path.write_text(text.replace(old, new, 1))


def test_versions_do_not_depend_on_the_install_path_and_change_only_with_what_a_stage_imports(tmp_path):
    root = _copy_packages(tmp_path / "copy")  # another path, and no __pycache__
    before = {m: cv.code_version(m, root=root) for m in STAGE_MODULES}
    assert {m: v.version for m, v in before.items()} == {m: cv.code_version(m).version for m in STAGE_MODULES}

    lam = root / "vipra_jax" / "models" / "lam.py"
    _edit(lam, "from __future__ import annotations\n", "from __future__ import annotations\n# a new comment\n")
    _edit(lam, '"""', '"""A changed docstring. ')
    assert {m: cv.code_version(m, root=root).version for m in STAGE_MODULES} == {
        m: v.version for m, v in before.items()
    }
    lam.write_text(lam.read_text() + "\nLAM_EDITED = 1\n")
    after = {m: cv.code_version(m, root=root) for m in STAGE_MODULES}
    changed = {m for m in STAGE_MODULES if after[m].version != before[m].version}
    assert changed == {"stages.latent"}
    assert cv.changed(before["stages.latent"], after["stages.latent"]) == ["vipra_jax.models.lam"]

    # A new import brings a module into the closure; the manifest's record says so.
    _edit(root / "stages" / "collect.py", "import functools\n", "import functools\n\nimport vipra_jax.models.lam\n")
    grown = cv.code_version("stages.collect", root=root)
    diff = cv.changed(before["stages.collect"], grown)
    assert diff[0] == "stages.collect" and "+vipra_jax.models.lam" in diff and "+vipra_jax.models" in diff
    assert all(d.startswith("+") for d in diff[1:])

    # Editing the config module (presets, schema) moves no code version.
    _edit(root / "vipra_jax" / "config.py", "SIMPLER_TASKS = ", "UNUSED = 1\nSIMPLER_TASKS = ")
    _edit(root / "vipra_jax" / "presets.py", '"latent.flow_levels": 2', '"latent.flow_levels": 3')
    assert cv.code_version("stages.tokenizer", root=root).version == before["stages.tokenizer"].version
    assert cv.code_version("stages.latent", root=root).version == after["stages.latent"].version


def _pipeline_ids(monkeypatch, codes: dict[str, str]) -> dict[str, str]:
    """The tiny pipeline's artifact ids (both trunks, ViPRA-FM and Scratch-FM) with these module code versions,
    wired by `pipeline.build_chain` itself but computed, not built."""
    ids: dict[str, str] = {}

    def plan(stage, cfg, seed, store, inputs, log=None):
        input_ids = {r: a.id for r, a in inputs.items()}
        id_ = artifact_id(
            stage.name,
            stage.schema_version,
            stage.config_of(cfg),
            input_ids,
            seed,
            code_version=codes[stage.code.module],
        )
        return Artifact(Path(id_), {"id": id_, "stage": stage.name})

    monkeypatch.setattr(pipeline, "build", plan)
    tiny = C.preset("tiny")
    for trunk, init in (("vipra", "pretrained"), ("scratch", "scratch")):
        chain = pipeline.build_chain(pipeline.variant(tiny, {"finetune.init": init}), 0, None)
        ids.update({(k if k not in ("policy", "eval") else f"{trunk}_{k}"): a.id for k, a in chain.items()})
    return ids


def test_a_code_change_moves_its_stage_and_everything_downstream_and_nothing_else(tmp_path, monkeypatch):
    root = _copy_packages(tmp_path / "copy")
    today = {m: cv.code_version(m, root=root).version for m in STAGE_MODULES}
    base = _pipeline_ids(monkeypatch, today)
    assert base == _pipeline_ids(monkeypatch, dict(today))
    assert len(base) == 12 and len(set(base.values())) == 12

    lam = root / "vipra_jax" / "models" / "lam.py"
    lam.write_text(lam.read_text() + "\nLAM_EDITED = 1\n")
    edited = _pipeline_ids(monkeypatch, {m: cv.code_version(m, root=root).version for m in STAGE_MODULES})
    moved = sorted(k for k in base if edited[k] != base[k])
    assert moved == ["labels", "latent", "pretrain", "vipra_eval", "vipra_policy"]

    scoring = root / "evals" / "scoring.py"
    scoring.write_text(scoring.read_text() + "\nSCORING_EDITED = 1\n")
    scored = _pipeline_ids(monkeypatch, {m: cv.code_version(m, root=root).version for m in STAGE_MODULES})
    assert sorted(k for k in base if scored[k] != edited[k]) == ["scratch_eval", "vipra_eval"]


def test_the_same_code_gives_the_same_versions_in_another_process():
    script = (
        "import json; from vipra_jax import code_version as cv; "
        f"print(json.dumps({{m: cv.code_version(m).record() for m in {list(STAGE_MODULES)!r}}}))"
    )
    env = {**os.environ, "PYTHONHASHSEED": "12345", "PYTHONPATH": str(cv.ROOT)}  # other set and dict orders
    out = subprocess.run(
        [sys.executable, "-c", script], capture_output=True, text=True, timeout=300, cwd="/", env=env, check=True
    ).stdout
    assert json.loads(out) == {m: cv.code_version(m).record() for m in STAGE_MODULES}
    assert json.loads(out)["stages.tokenizer"] == tokenizer.TOKENIZER.code.record()
    assert pretrain.PRETRAIN.code.version != tokenizer.TOKENIZER.code.version


def test_a_stage_run_as_main_has_its_module_s_version(monkeypatch):
    # `python -m stages.tokenizer` runs the module as __main__; its functions' __module__ is "__main__".
    main = types.ModuleType("__main__")
    main.__spec__ = importlib.util.find_spec("stages.tokenizer")
    monkeypatch.setitem(sys.modules, "__main__", main)
    assert cv.module_name("__main__") == "stages.tokenizer"
    assert cv.of_module("__main__") == tokenizer.TOKENIZER.code


def test_records_round_trip_and_refuse_tampering():
    code = finetune.FINETUNE.code
    assert CodeVersion.from_record(json.loads(json.dumps(code.record()))) == code
    record = code.record()
    record["modules"] = {**record["modules"], "stages.finetune": "0" * 64}
    with pytest.raises(CodeVersionError, match="its modules hash to"):
        CodeVersion.from_record(record)
    with pytest.raises(CodeVersionError, match="missing field 'modules'"):
        CodeVersion.from_record({"version": code.version, "module": code.module})
    assert dataclasses.replace(code, modules={}).version != code.version
    with pytest.raises(CodeVersionError, match="no_such_module: not a module of vipra_jax, stages, evals"):
        cv.of_module("no_such_module")
    assert cv.current("no_such_module") is None
