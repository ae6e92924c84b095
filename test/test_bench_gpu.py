"""``structpose bench gpu``: its CPU quick form, and that it needs torch, numpy and OpenCV only."""

import subprocess
import sys

import pytest
import torch
from ros_support import REPO

#: Run the command with these packages made unimportable (a bare GPU machine lacks them).
BLOCKED = ("torchvision", "yaml", "rclpy", "mcap", "mcap_ros2", "rosbags", "tqdm", "matplotlib",
           "sensor_msgs", "geometry_msgs")
RUNNER = f"""
import runpy, sys
for name in {BLOCKED!r}:
    sys.modules[name] = None  # what 'not installed' looks like to import and find_spec
sys.argv = ["structpose"] + sys.argv[1:]
runpy.run_module("structpose_ros.tools.cli", run_name="__main__")
"""


def _bench(*args):
    return subprocess.run([sys.executable, "-c", RUNNER, "bench", "gpu", *args],
                          capture_output=True, text=True, timeout=600, cwd=REPO)


@pytest.mark.e2e
def test_bench_gpu_quick_on_cpu_prints_both_tables_without_the_optional_packages():
    res = _bench("--device", "cpu", "--quick")
    assert res.returncode == 0, res.stdout[-3000:] + res.stderr[-3000:]
    out = res.stdout
    assert "inference, 160x120" in out and "training (stage-1 steps)" in out
    assert "float32 channels_last" in out and "float16 autocast          skipped: CUDA only" in out
    assert "map 1000 frames" in out and " h\n" in out


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA device")
def test_bench_gpu_quick_on_cuda_times_every_backend():
    res = _bench("--device", "cuda", "--quick")
    assert res.returncode == 0, res.stdout[-3000:] + res.stderr[-3000:]
    assert "float32 CUDA graph" in res.stdout and "skipped: CUDA only" not in res.stdout


def test_bench_gpu_says_when_cuda_is_missing():
    if torch.cuda.is_available():
        pytest.skip("this machine has CUDA")
    res = _bench("--device", "cuda")
    assert res.returncode == 2 and "CUDA is not available" in res.stdout
