"""Where the artifact store is when no `--store` is given: `$VIPRA_ARTIFACTS`, else `./artifacts`.

A variable that is set but empty (or only blanks) is an error, never the current directory: `Path('')` is `.`,
and a store guessed that way would make `gc` act on whatever the working directory holds.
"""

from __future__ import annotations

import os

from vipra_jax.artifacts import ArtifactError, Store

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
