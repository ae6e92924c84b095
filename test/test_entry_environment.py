"""The executables set OMP_WAIT_POLICY before torch loads (and keep a value the user set)."""

import os
import subprocess
import sys
from pathlib import Path

import pytest
from ros_support import ros_env

BIN = Path(sys.executable).parent
#: Put on PYTHONPATH as sitecustomize: records OMP_WAIT_POLICY at the moment torch is
#: imported, then ends the process (what it would do after is not the question).
PROBE = '''
import os, sys

class _TorchImportProbe:
    def find_spec(self, name, path=None, target=None):
        if name == "torch":
            with open(os.environ["STRUCTPOSE_TORCH_PROBE"], "a") as f:
                f.write(repr(os.environ.get("OMP_WAIT_POLICY")) + "\\n")
            os._exit(0)
        return None

sys.meta_path.insert(0, _TorchImportProbe())
'''


def _policy_when_torch_loaded(tmp_path: Path, argv: list[str], **env_extra: str) -> str:
    hook = tmp_path / "hook"
    hook.mkdir(exist_ok=True)
    (hook / "sitecustomize.py").write_text(PROBE)
    probe = tmp_path / "probe.txt"
    probe.unlink(missing_ok=True)
    env = ros_env()
    env.pop("OMP_WAIT_POLICY", None)
    env.update(PYTHONPATH=str(hook), STRUCTPOSE_TORCH_PROBE=str(probe), **env_extra)
    subprocess.run(argv, env=env, capture_output=True, text=True, timeout=120)
    assert probe.is_file(), f"{argv[0]} did not import torch"
    return probe.read_text().splitlines()[0]


def test_the_probe_sees_an_unset_policy_in_a_plain_interpreter(tmp_path):
    assert _policy_when_torch_loaded(tmp_path, [sys.executable, "-c", "import torch"]) == "None"


def test_structpose_sets_the_policy_before_torch_loads(tmp_path):
    argv = [str(BIN / "structpose"), "bench", "latency", "--repeats", "1", "--warmup", "0",
            "--sizes", "64x48"]
    assert _policy_when_torch_loaded(tmp_path, argv) == "'PASSIVE'"
    assert _policy_when_torch_loaded(tmp_path, argv, OMP_WAIT_POLICY="ACTIVE") == "'ACTIVE'"


def test_relocalize_sets_the_policy_before_torch_loads(tmp_path):
    # a missing checkpoint: the node imports torch, refuses to start and exits
    argv = [str(BIN / "relocalize"), "--ros-args", "-p",
            f"model_path:={tmp_path / 'missing.pt'}"]
    assert _policy_when_torch_loaded(tmp_path, argv) == "'PASSIVE'"


@pytest.mark.parametrize("module", ["structpose_ros.tools.cli", "structpose_ros.node.main"])
def test_entry_modules_load_without_torch(module):
    code = f"import sys, {module}; print('torch' in sys.modules)"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         env=dict(os.environ), timeout=60)
    assert out.stdout.strip() == "False", out.stderr
