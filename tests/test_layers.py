"""The import graph holds the layers of pyproject.toml ([tool.importlinter]): machine at the bottom; plant_rt,
drivers and controllers on it and independent of each other; recordings above them; hil on top. A wrong
import anywhere fails here, with import-linter's report of the chain that breaks a contract."""

import os
import pathlib
import subprocess
import sys

ROOT = pathlib.Path(__file__).resolve().parents[1]


def test_lint_imports_keeps_every_contract():
    exe = pathlib.Path(sys.executable).with_name("lint-imports")
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    done = subprocess.run([str(exe), "--no-cache"], cwd=ROOT, env=env, capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stdout + done.stderr
    assert "0 broken" in done.stdout and " KEPT" in done.stdout
