"""Style: ruff (pycodestyle, pyflakes, pep257 docstrings, bugbear) over package and tests."""

import shutil
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
RUFF_ARGS = ["--line-length", "100", "--select", "E,W,F,D,B",
             "--ignore", "D105,D107,D203,D213,D401,D413,B905",
             "--per-file-ignores", "test/*:D101", "--per-file-ignores", "test/*:D102",
             "--per-file-ignores", "test/*:D103"]


@pytest.mark.linter
def test_ruff_finds_no_problems():
    ruff = shutil.which("ruff") or str(Path(sys.executable).with_name("ruff"))
    result = subprocess.run([ruff, "check", *RUFF_ARGS, "structpose_ros", "test", "setup.py"],
                            cwd=ROOT, capture_output=True, text=True)
    assert result.returncode == 0, result.stdout + result.stderr
