"""Where the artifact store is when no `--store` is given: `$VIPRA_ARTIFACTS`, else `./artifacts`; and what every
command line shares: the `--store` option (`add_store_arg`), the one error handler (`run_command`) and the program
name in usage lines (`command_prog`).

A variable that is set but empty (or only blanks) is an error, never the current directory: `Path('')` is `.`,
and a store guessed that way would make `gc` act on whatever the working directory holds.
"""

from __future__ import annotations

import argparse
import os
import sys
from collections.abc import Callable

from vipra_jax.artifacts import ArtifactError, Store
from vipra_jax.fields import ConfigError

DEFAULT_STORE_ENV = "VIPRA_ARTIFACTS"
DEFAULT_STORE_DIR = "artifacts"


def default_store_root() -> str:
    value = os.environ.get(DEFAULT_STORE_ENV)
    if value is None:
        return DEFAULT_STORE_DIR
    if not value.strip():
        raise ArtifactError(
            f"${DEFAULT_STORE_ENV} is set but empty; unset it (the store is then ./{DEFAULT_STORE_DIR}) or set it "
            "to the store's directory"
        )
    return value


def default_store(*, lock_timeout: float | None = None) -> Store:
    return Store(default_store_root(), lock_timeout=lock_timeout)


def store_from_arg(arg: str | None, *, lock_timeout: float | None = None) -> Store:
    """`--store DIR` if given (an empty one is an error, not the current directory), else the default store."""
    return Store(arg, lock_timeout=lock_timeout) if arg is not None else default_store(lock_timeout=lock_timeout)


STORE_HELP = f"artifact store root (default ${DEFAULT_STORE_ENV} or ./{DEFAULT_STORE_DIR})"


def add_store_arg(parser: argparse.ArgumentParser, *, what: str = "", required: bool = False) -> None:
    """`--store DIR` as every command takes it (None: the default store; `store_from_arg` resolves it).
    `required`: a command that must be told which store (a report about one run's store) has no default."""
    help_ = (
        f"artifact store root{'' if not what else '; ' + what}"
        if required
        else STORE_HELP + (f"; {what}" if what else "")
    )
    parser.add_argument("--store", default=None, required=required, metavar="DIR", help=help_)


def command_prog(module_form: str) -> str:
    """The program name a command's usage line shows: `vipra X` when the `vipra` entry point runs it (it sets
    `sys.argv[0]` to that, stages/cli.py), else the command's own form (`python -m stages.X`)."""
    return sys.argv[0] if sys.argv and sys.argv[0].startswith("vipra ") else module_form


# What a command refuses with one line: a config key or value, a missing or bad artifact, a build that is there.
COMMAND_ERRORS: tuple[type[Exception], ...] = (ConfigError, ArtifactError, FileExistsError)


def run_command(body: Callable[[], int | None], *errors: type[Exception]) -> int:
    """Run a command's body; a refusal (`COMMAND_ERRORS`, plus the command's own `errors`) is one line
    `error: ...` on stderr and exit status 2, never a traceback."""
    try:
        return body() or 0
    except (*COMMAND_ERRORS, *errors) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
