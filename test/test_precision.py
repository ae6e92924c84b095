"""The network's precision: the auto rule, refusals, agreement with float32, the benchmark."""

import subprocess
import sys

import numpy as np
import pytest
import torch
from ros_support import REPO

from structpose_ros.model.precision import PrecisionError, cpu_flags, resolve_precision

CPU = torch.device("cpu")


def test_auto_takes_bfloat16_only_where_the_cpu_has_bf16_units():
    assert resolve_precision("auto", CPU, {"avx2", "amx_bf16"})[0] == "bfloat16"
    assert resolve_precision("auto", CPU, {"avx512_bf16"})[0] == "bfloat16"
    precision, why = resolve_precision("auto", CPU, {"avx2", "avx512f", "avx512_vnni"})
    assert precision == "float32" and "amx_bf16" in why
    assert resolve_precision("bfloat16", CPU, set()) == ("bfloat16", "requested")


def test_impossible_precisions_are_refused_by_name():
    with pytest.raises(PrecisionError, match="float16 runs on CUDA only"):
        resolve_precision("float16", CPU)
    with pytest.raises(PrecisionError, match="must be one of"):
        resolve_precision("int4", CPU)


def test_cpu_flags_come_from_the_flags_line(tmp_path):
    info = tmp_path / "cpuinfo"
    info.write_text("processor\t: 0\nmodel name\t: Xeon\nflags\t\t: fpu avx2 amx_bf16\n")
    assert cpu_flags(info) == {"fpu", "avx2", "amx_bf16"}
    assert cpu_flags(tmp_path / "missing") == set()


def test_bfloat16_predict_stays_close_to_float32_and_is_deterministic(tiny_checkpoint):
    from structpose_ros.model.relocalizer import Relocalizer

    f32 = Relocalizer(tiny_checkpoint, device="cpu")
    bf16 = Relocalizer(tiny_checkpoint, device="cpu", precision="bfloat16")
    assert bf16.precision == "bfloat16"
    rgb = np.random.default_rng(0).integers(0, 256, (120, 160, 3), dtype=np.uint8)
    a, b = f32.predict(rgb, f32.camera.K), bf16.predict(rgb, f32.camera.K)
    assert b.depth_m.dtype == np.float32
    np.testing.assert_allclose(b.depth_m, a.depth_m, rtol=0.05)
    np.testing.assert_array_equal(b.pose_cam_to_world,
                                  bf16.predict(rgb, f32.camera.K).pose_cam_to_world)


def test_bench_latency_prints_the_cpu_flags_and_a_row_per_precision():
    res = subprocess.run([sys.executable, "-m", "structpose_ros.tools.cli", "bench", "latency",
                          "--sizes", "64x48", "--repeats", "1", "--warmup", "0"],
                         capture_output=True, text=True, timeout=300, cwd=REPO)
    assert res.returncode == 0, res.stdout + res.stderr
    assert "bf16 units:" in res.stdout and "flags:" in res.stdout
    assert "float32 channels_last" in res.stdout and "bfloat16 channels_last" in res.stdout
