"""A separate process that builds one artifact; used by the store's concurrency tests.

usage: python store_worker.py ROOT CALLS_LOG SLEEP_SECONDS
"""

import os
import sys
import time
from pathlib import Path

from vipra_jax.artifacts import Store
from vipra_jax.code_version import CodeVersion

CODE = CodeVersion("tests.store_worker", {"tests.store_worker": "0" * 64})


def main() -> None:
    root, calls_log, delay = sys.argv[1], Path(sys.argv[2]), float(sys.argv[3])

    def produce(build_dir: Path) -> dict:
        with open(calls_log, "a") as f:
            f.write(f"{os.getpid()}\n")
        (build_dir / "payload.bin").write_bytes(bytes(range(256)) * 64)
        print("producing", flush=True)
        time.sleep(delay)
        (build_dir / "sub").mkdir()
        (build_dir / "sub" / "second.txt").write_text("complete\n")
        return {"value": 1.0}

    art, built = Store(root).build("toy", 1, {"a": 1}, {}, 0, produce, code=CODE)
    print(f"{art.path} {built}", flush=True)


if __name__ == "__main__":
    main()
