"""Where the artifact store is when no `--store` is given: `$VIPRA_ARTIFACTS`, else `./artifacts`."""

from __future__ import annotations

import os

from vipra_jax.artifacts import Store

DEFAULT_STORE_ENV = "VIPRA_ARTIFACTS"


def default_store() -> Store:
    return Store(os.environ.get(DEFAULT_STORE_ENV, "artifacts"))
