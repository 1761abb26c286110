"""The code is ruff clean (the rules are pyproject.toml's [tool.ruff]): the suite fails on a
lint finding, so CI (the README's test command) runs the linter too."""

import shutil
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def test_ruff_finds_nothing():
    ruff = shutil.which("ruff", path=str(Path(sys.executable).parent)) or shutil.which("ruff")
    # ruff is in the test extra (scripts/setup.sh installs it): missing is a failure
    assert ruff is not None, "ruff is not installed: pip install -e '.[test]'"
    out = subprocess.run([ruff, "check", "src", "tests", "scripts", "examples"], cwd=ROOT,
                         capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stdout + out.stderr
