"""Style: ruff (pycodestyle, pyflakes, pep257 docstrings, bugbear, imports, complexity).

The rules live in ruff.toml at the repository root, where editors find them too.
"""

import shutil
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


@pytest.mark.linter
def test_ruff_finds_no_problems():
    ruff = shutil.which("ruff") or str(Path(sys.executable).with_name("ruff"))
    result = subprocess.run([ruff, "check", "--config", "ruff.toml", "structpose_ros", "test",
                             "setup.py"], cwd=ROOT, capture_output=True, text=True)
    assert result.returncode == 0, result.stdout + result.stderr
