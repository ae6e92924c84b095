"""Type check: mypy over the package with the settings of setup.cfg (cache in .mypy_cache)."""

import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


@pytest.mark.linter
def test_mypy_finds_no_type_errors():
    result = subprocess.run([sys.executable, "-m", "mypy", "--config-file", "setup.cfg"],
                            cwd=ROOT, capture_output=True, text=True, timeout=600)
    assert result.returncode == 0, result.stdout + result.stderr


@pytest.mark.linter
def test_no_module_level_type_ignores_and_every_ignore_names_its_code():
    offenders = []
    for path in sorted((ROOT / "structpose_ros").rglob("*.py")):
        for n, line in enumerate(path.read_text().splitlines(), 1):
            if "# mypy:" in line or ("type: ignore" in line and "type: ignore[" not in line):
                offenders.append(f"{path.relative_to(ROOT)}:{n}: {line.strip()}")
    setup_cfg = (ROOT / "setup.cfg").read_text()
    assert "ignore_errors" not in setup_cfg
    assert not offenders, offenders
