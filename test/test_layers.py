"""Layer rules (import-linter contracts in setup.cfg): they hold; a planted import breaks them."""

import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
LINT_IMPORTS = shutil.which("lint-imports") or str(Path(sys.executable).with_name("lint-imports"))


def _lint_imports(root: Path) -> subprocess.CompletedProcess:
    """lint-imports on the package under ``root`` (which shadows the installed one)."""
    env = dict(os.environ, PYTHONPATH=str(root))
    return subprocess.run([LINT_IMPORTS, "--config", str(root / "setup.cfg"), "--no-cache"],
                          cwd=root, env=env, capture_output=True, text=True, timeout=300)


@pytest.mark.linter
def test_every_layer_contract_is_kept():
    result = _lint_imports(ROOT)
    assert result.returncode == 0, result.stdout + result.stderr
    assert "8 kept, 0 broken" in result.stdout


@pytest.mark.linter
@pytest.mark.parametrize("module,line,contract", [
    ("core/geometry.py", "import rclpy", "(a)"),
    ("training/losses.py", "from sensor_msgs.msg import Image", "(a)"),
    ("msgs/images.py", "import torch", "(b)"),
    ("node/config.py", "from structpose_ros.model import checkpoint", "(b)"),
    ("training/sources.py", "import mcap", "(c)"),
    ("evaluation/metrics.py", "from structpose_ros.node import config", "(d)"),
    ("model/kabsch.py", "from structpose_ros.datasets import synthetic", "(e)"),
    ("core/geometry.py", "from structpose_ros.msgs import topics", "(f)"),
    ("msgs/topics.py", "from structpose_ros.bag import config", "(g)"),
    # (h), the layers: upward imports, and imports between independent siblings
    ("core/gate.py", "from structpose_ros.evaluation import metrics", "(h)"),
    ("evaluation/metrics.py", "from structpose_ros.baselines import pnp", "(h)"),
    ("node/main.py", "from structpose_ros.bench import gpu", "(h)"),
    ("datasets/synthetic.py", "from structpose_ros.model import config", "(h)"),
])
def test_a_planted_import_breaks_its_contract(tmp_path, module, line, contract):
    shutil.copytree(ROOT / "structpose_ros", tmp_path / "structpose_ros",
                    ignore=shutil.ignore_patterns("__pycache__"))
    shutil.copy(ROOT / "setup.cfg", tmp_path / "setup.cfg")
    path = tmp_path / "structpose_ros" / module
    path.write_text(path.read_text() + f"\n{line}  # planted by the test\n")
    result = _lint_imports(tmp_path)
    assert result.returncode != 0, result.stdout
    broken = result.stdout.split("Broken contracts", 1)[1]
    assert contract in broken and module.replace("/", ".")[:-3] in broken, result.stdout


@pytest.mark.linter
def test_a_new_folder_of_the_package_must_be_given_its_layer(tmp_path):
    shutil.copytree(ROOT / "structpose_ros", tmp_path / "structpose_ros",
                    ignore=shutil.ignore_patterns("__pycache__"))
    shutil.copy(ROOT / "setup.cfg", tmp_path / "setup.cfg")
    (tmp_path / "structpose_ros" / "newroom").mkdir()
    (tmp_path / "structpose_ros" / "newroom" / "__init__.py").write_text('"""New."""\n')
    result = _lint_imports(tmp_path)
    assert result.returncode != 0, result.stdout
    broken = result.stdout.split("Broken contracts", 1)[1]
    assert "(h)" in broken and "structpose_ros.newroom" in broken, result.stdout
