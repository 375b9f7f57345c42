"""Run a script in a fresh process that sees 8 fake CPU devices (the sharding tests' one way to get a mesh)."""

import json
import os
import subprocess
import sys


def run_on_8_devices(tmp_path, source: str, *args: str, timeout: int = 900) -> dict:
    """Run `source` with `args`; its last stdout line is JSON.

    The device count is added to the suite's `XLA_FLAGS`, and the checkout to its `PYTHONPATH`, rather than
    replacing them: the MJX scheduler flag of the Makefile and tests/conftest.py must reach every process that could
    run the physics.
    """
    script = tmp_path / "script.py"
    script.write_text(source)
    flags = f"{os.environ.get('XLA_FLAGS', '')} --xla_force_host_platform_device_count=8".strip()
    path = os.pathsep.join(p for p in (os.getcwd(), os.environ.get("PYTHONPATH")) if p)
    env = {**os.environ, "XLA_FLAGS": flags, "PYTHONPATH": path}
    res = subprocess.run([sys.executable, str(script), *args], env=env, capture_output=True, text=True, timeout=timeout)
    assert res.returncode == 0, res.stderr[-3000:]
    return json.loads(res.stdout.strip().splitlines()[-1])
