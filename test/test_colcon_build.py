"""The package builds with colcon in a fresh workspace and its installed node starts."""

import shutil
import subprocess
import sys
from pathlib import Path

import pytest
from ros_support import REPO, ros_env

from structpose_ros.node.relocalize import READY_TEXT
from structpose_ros.tools.processes import NodeProcess

COLCON = Path(sys.executable).with_name("colcon")
PACKAGE_FILES = ("setup.py", "setup.cfg", "package.xml", "resource", "config", "structpose_ros")


@pytest.fixture
def workspace(tmp_path):
    if not COLCON.exists():
        pytest.skip(f"colcon is not installed next to {sys.executable} "
                    "(pip install colcon-common-extensions ros-jazzy-ament-package)")
    src = tmp_path / "ws" / "src" / "structpose_ros"
    src.mkdir(parents=True)
    for name in PACKAGE_FILES:
        path = REPO / name
        if path.is_dir():
            shutil.copytree(path, src / name, ignore=shutil.ignore_patterns("__pycache__"))
        else:
            shutil.copy2(path, src / name)
    return tmp_path / "ws"


@pytest.mark.e2e
def test_colcon_build_installs_a_relocalize_executable_that_reports_ready(workspace, tmp_path):
    from conftest import make_checkpoint

    env = dict(ros_env())
    env["PATH"] = f"{COLCON.parent}:{env.get('PATH', '')}"
    env.pop("PYTHONPATH", None)  # the node must run from the install space, not the repo
    build = subprocess.run([str(COLCON), "build", "--event-handlers", "console_direct-"],
                           cwd=workspace, env=env, capture_output=True, text=True, timeout=300)
    assert build.returncode == 0, build.stdout + build.stderr
    install = workspace / "install"
    exe = install / "structpose_ros" / "lib" / "structpose_ros" / "relocalize"
    assert exe.is_file()
    lifecycle = exe.with_name("relocalize_lifecycle")
    help_run = subprocess.run([str(lifecycle), "--help"], env=env, capture_output=True,
                              text=True, timeout=60)
    assert help_run.returncode == 0 and "lifecycle" in help_run.stdout, help_run.stderr
    share = install / "structpose_ros" / "share"
    assert (share / "ament_index" / "resource_index" / "packages" / "structpose_ros").is_file()
    params = share / "structpose_ros" / "config" / "relocalize.yaml"
    assert params.is_file()
    ckpt = make_checkpoint(tmp_path / "tiny.pt")
    script = (f"source {install}/setup.bash && python -c 'import ament_index_python as a, "
              f"structpose_ros as s; print(a.get_package_share_directory(\"structpose_ros\"), "
              f"s.__file__)' && exec {exe} "
              f"--ros-args --params-file {params} -p model_path:={ckpt} -p device:=cpu")
    proc = NodeProcess(["bash", "-c", script], tmp_path / "installed.log", env, cwd=tmp_path)
    try:
        proc.wait_ready(READY_TEXT, 60)
        share_dir, module_file = proc.output.splitlines()[0].split()
        assert share_dir == str(share / "structpose_ros")
        assert module_file.startswith(str(install))  # the installed copy, not the repository
    finally:
        assert proc.stop() == 0, proc.output[-2000:]
