"""Drop the notice mujoco-mjx prints on import when NVIDIA Warp is not installed.

mujoco-mjx's `mujoco/mjx/warp/__init__.py` runs `import warp` (and its bundled `mujoco_warp`) when `mujoco.mjx` is
imported and prints `Failed to import warp: ...` and `Failed to import mujoco_warp: ...` to stdout where that
fails: twice in every command. Without warp-lang the project steps MJX with `impl="jax"` only: the one backend that
needs Warp (`physics.backend warp`, `vipra_jax/envs/warp.py`) refuses in its own line, so the notice says nothing
about a run. `install` (run by `vipra_jax/__init__.py`, so before any of our modules imports MJX or brax) wraps
that one module's import: those two lines are dropped and anything else it prints passes through. Nothing is
imported early: the hook acts only when something imports `mujoco.mjx`.
"""

from __future__ import annotations

import contextlib
import importlib.abc
import importlib.machinery
import io
import sys

MODULE = "mujoco.mjx.warp"
NOTICE = ("Failed to import warp:", "Failed to import mujoco_warp:")


class _QuietLoader(importlib.abc.Loader):
    """The module's own loader, with its stdout filtered while it executes."""

    def __init__(self, inner: importlib.abc.Loader) -> None:
        self.inner = inner

    def create_module(self, spec):
        return self.inner.create_module(spec)

    def exec_module(self, module) -> None:
        printed = io.StringIO()
        try:
            with contextlib.redirect_stdout(printed):
                self.inner.exec_module(module)
        finally:
            for line in printed.getvalue().splitlines(keepends=True):
                if not line.startswith(NOTICE):
                    sys.stdout.write(line)


class _QuietFinder(importlib.abc.MetaPathFinder):
    def find_spec(self, name, path, target=None):
        if name != MODULE:
            return None
        spec = importlib.machinery.PathFinder.find_spec(name, path, target)
        if spec is not None and spec.loader is not None:
            spec.loader = _QuietLoader(spec.loader)
        return spec


def install() -> None:
    """Put the filter in front of the import system (once per process; a no-op once the module is imported)."""
    if MODULE not in sys.modules and not any(isinstance(f, _QuietFinder) for f in sys.meta_path):
        sys.meta_path.insert(0, _QuietFinder())
