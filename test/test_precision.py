"""The network's precision: the auto rule, refusals, agreement with float32, the benchmark."""

import subprocess
import sys

import numpy as np
import pytest
import torch
from ros_support import REPO

from structpose_ros.model.precision import PrecisionError, cpu_flags, resolve_precision

CPU = torch.device("cpu")
#: Intrinsics of a 64x48 network input (pixels), for calibrations on random images.
K = torch.tensor([[[60.0, 0.0, 32.0], [0.0, 60.0, 24.0], [0.0, 0.0, 1.0]]])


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


@pytest.mark.e2e
def test_bench_latency_prints_the_cpu_flags_and_a_row_per_precision_and_trunk():
    res = subprocess.run([sys.executable, "-m", "structpose_ros.tools.cli", "bench", "latency",
                          "--sizes", "64x48", "--repeats", "1", "--warmup", "0",
                          "--trunks", "resnet34,resnet18"],
                         capture_output=True, text=True, timeout=300, cwd=REPO)
    assert res.returncode == 0, res.stdout + res.stderr
    assert "bf16 units:" in res.stdout and "flags:" in res.stdout
    assert "float32 channels_last" in res.stdout and "bfloat16 channels_last" in res.stdout
    lines = res.stdout.splitlines()
    at = next(i for i, line in enumerate(lines) if "64x48 resnet18 float32 channels_last" in line)
    assert "vs resnet34" in lines[at + 1]   # the smaller trunk's ratio to the paper's
    if "avx2" in cpu_flags():
        assert "int8 (one graph)" in res.stdout


def test_bench_latency_refuses_an_unknown_trunk_in_one_line_naming_the_choices():
    res = subprocess.run([sys.executable, "-m", "structpose_ros.tools.cli", "bench", "latency",
                          "--trunks", "resnet34,resnet50"],
                         capture_output=True, text=True, timeout=120, cwd=REPO)
    assert res.returncode == 2 and "Traceback" not in res.stdout + res.stderr
    assert res.stdout.strip() == ("structpose bench latency: --trunks 'resnet50' is none of "
                                  "resnet34, resnet18")


def test_bench_latency_splits_a_trained_models_predict_and_judges_the_20_ms_claim(tmp_path):
    from conftest import make_checkpoint
    from tiny_scene import write_tiny_scene

    scene = write_tiny_scene(tmp_path / "room", test_frames=3)
    ckpt = make_checkpoint(tmp_path / "tiny.pt", 64, 48)
    res = subprocess.run([sys.executable, "-m", "structpose_ros.tools.cli", "bench", "latency",
                          "--sizes", "64x48", "--repeats", "1", "--warmup", "0",
                          "--precisions", "float32", "--checkpoint", str(ckpt), "--scene",
                          str(scene), "--frames", "3"],
                         capture_output=True, text=True, timeout=300, cwd=REPO)
    assert res.returncode == 0, res.stdout + res.stderr
    line = next(x for x in res.stdout.splitlines() if "float32 predict, median ms:" in x)
    parts = dict(p.rsplit(" ", 1) for p in line.split(": ", 1)[1].split(", "))
    assert set(parts) == {"resize", "network", "solver", "confidence", "rest", "total"}
    assert all(float(v) >= 0 for k, v in parts.items() if k != "rest")
    assert "predict <= 20 ms at 64x48 from 160x120 images: fastest float32" in res.stdout
    assert "[PASS]" in res.stdout or "[FAIL]" in res.stdout


def test_auto_takes_a_checked_int8_on_avx2_unless_the_cpu_has_amx():
    assert resolve_precision("auto", CPU, {"avx2"}, int8_checked=True)[0] == "int8"
    precision, why = resolve_precision("auto", CPU, {"avx2"}, int8_checked=False)
    assert precision == "float32" and "int8 calibration" in why
    assert resolve_precision("auto", CPU, {"sse4_2"}, int8_checked=True)[0] == "float32"
    # avx512_bf16 without AMX: int8 measured faster than bfloat16; bfloat16 without a check
    zen4 = {"avx2", "avx512f", "avx512_vnni", "avx512_bf16"}
    assert resolve_precision("auto", CPU, zen4, int8_checked=True)[0] == "int8"
    assert resolve_precision("auto", CPU, zen4, int8_checked=False)[0] == "bfloat16"
    assert resolve_precision("auto", CPU, zen4)[0] == "bfloat16"   # training: no int8
    assert resolve_precision("auto", CPU, {"avx2", "amx_bf16", "avx512_bf16"},
                             int8_checked=True)[0] == "bfloat16"


def test_int8_is_refused_off_the_cpu_and_without_avx2():
    with pytest.raises(PrecisionError, match="int8 runs on the CPU only"):
        resolve_precision("int8", torch.device("cuda"), {"avx2"})
    with pytest.raises(PrecisionError, match="needs a CPU with avx2"):
        resolve_precision("int8", CPU, {"sse4_2"})


needs_avx2 = pytest.mark.skipif("avx2" not in cpu_flags(), reason="int8 kernels need AVX2")


@needs_avx2
def test_int8_without_a_calibration_names_the_command_that_makes_one(tiny_checkpoint):
    from structpose_ros.model.quantize import QuantisationError
    from structpose_ros.model.relocalizer import Relocalizer

    with pytest.raises(QuantisationError, match="structpose quantize"):
        Relocalizer(tiny_checkpoint, device="cpu", precision="int8")


@pytest.mark.e2e
@needs_avx2
def test_quantize_stores_a_calibration_that_gives_close_and_repeatable_int8_poses(tmp_path):
    from conftest import make_checkpoint
    from tiny_scene import write_tiny_scene

    from structpose_ros.model.checkpoint import load_checkpoint
    from structpose_ros.model.quantize import CHECKPOINT_KEY, FLOAT_MODULES
    from structpose_ros.model.relocalizer import Relocalizer

    scene = write_tiny_scene(tmp_path / "scene", train_frames=12, test_frames=1)
    ckpt = make_checkpoint(tmp_path / "tiny.pt", 64, 48)
    res = subprocess.run([sys.executable, "-m", "structpose_ros.tools.cli", "quantize",
                          str(ckpt), str(scene), "--frames", "4", "--max-float", "0",
                          "--write"],
                         capture_output=True, text=True, timeout=300, cwd=REPO)
    assert res.returncode == 0, res.stdout + res.stderr
    assert "calibrated on 4 training frames" in res.stdout
    assert "checked on 2 near-path validation frames" in res.stdout
    assert "choosing the float32 modules on 6 training frames" in res.stdout
    stored = load_checkpoint(ckpt).extra[CHECKPOINT_KEY]
    assert stored["frames"] == 4 and isinstance(stored["check"]["passed"], bool)
    assert stored["format"] == 3 and stored["float_modules"][:3] == list(FLOAT_MODULES)
    assert isinstance(stored["weight_observers"], dict)

    f32 = Relocalizer(ckpt, device="cpu", precision="float32")
    runs = [Relocalizer(ckpt, device="cpu", precision="int8") for _ in range(2)]
    rgb = np.random.default_rng(1).integers(0, 256, (48, 64, 3), dtype=np.uint8)
    a, b, c = (r.predict(rgb, f32.camera.K) for r in (f32, *runs))
    span = float(np.ptp(a.scene_coords)) + 1e-6
    assert np.abs(b.scene_coords - a.scene_coords).max() < 0.1 * span
    np.testing.assert_allclose(b.depth_m, a.depth_m, rtol=0.1)
    np.testing.assert_array_equal(b.pose_cam_to_world, c.pose_cam_to_world)


def test_quantize_without_validation_frames_is_a_one_line_error(tmp_path, tiny_checkpoint):
    from tiny_scene import write_tiny_scene

    scene = write_tiny_scene(tmp_path / "scene", train_frames=4, test_frames=1)
    res = subprocess.run([sys.executable, "-m", "structpose_ros.tools.cli", "quantize",
                          str(tiny_checkpoint), str(scene)],
                         capture_output=True, text=True, timeout=300, cwd=REPO)
    assert res.returncode == 1
    assert res.stderr.strip().splitlines()[-1].startswith("structpose quantize: ")
    assert "no posed near-path validation frame" in res.stderr and "Traceback" not in res.stderr


def test_float_module_search_keeps_the_module_that_lowers_the_excess_most_until_it_passes():
    from structpose_ros.evaluation.quantisation import choose_float_modules

    cost = {"layer1": 0.5, "layer4": 0.7, "up8": 0.1}   # excess removed by keeping each float
    tried = []

    def trial(names):
        tried.append(tuple(names))
        return 2.0 - sum(cost.get(n, 0.0) for n in names)

    keep, excess = choose_float_modules(trial, max_float=3, log=lambda _m: None)
    assert keep == ["layer4", "layer1"] and excess == pytest.approx(0.8)
    assert tried[0] == () and ("layer4", "layer1") in tried and len(set(tried)) == len(tried)
    keep, excess = choose_float_modules(trial, max_float=1, log=lambda _m: None)
    assert keep == ["layer4"] and excess == pytest.approx(1.3)
    keep, excess = choose_float_modules(lambda names: 2.0, max_float=3, log=lambda _m: None)
    assert keep == [] and excess == 2.0   # nothing helps: nothing kept float


def test_float_module_search_keeps_the_scene_branch_whole_where_no_single_module_passes():
    from structpose_ros.evaluation.quantisation import choose_float_modules
    from structpose_ros.model.quantize import GROUPS, float_modules

    branch = GROUPS["scene_branch"]

    def trial(names):   # the branch passes only whole; single modules barely help
        return 0.9 if set(branch) <= set(names) else 1.5 - 0.01 * len(names)

    keep, excess = choose_float_modules(trial, max_float=1, log=lambda _m: None)
    assert keep == list(branch) and excess == 0.9   # one round: the group counts once

    def layer3_passes(names):   # a single module that passes beats a group that passes lower
        return 0.95 if names == ["layer3"] else trial(names)

    keep, excess = choose_float_modules(layer3_passes, max_float=1, log=lambda _m: None)
    assert keep == ["layer3"] and excess == 0.95
    assert float_modules(["scene_branch"])[-len(branch):] == branch
    from structpose_ros.tools.quantize import _float_request
    assert _float_request("scene_branch,layer3") == [*branch[:3], "layer3", branch[3]]


def test_calibration_frames_are_spread_and_the_search_frames_spread_over_the_rest(tmp_path):
    from tiny_scene import write_tiny_scene

    from structpose_ros.evaluation.quantisation import calibration_and_search_frames, even_picks
    from structpose_ros.training.sources import FrameSource, SourceConfig

    assert even_picks(10, 4) == [0, 3, 6, 9] and even_picks(3, 8) == [0, 1, 2]
    assert even_picks(0, 4) == [] and even_picks(5, 0) == []
    source = FrameSource(write_tiny_scene(tmp_path / "room", train_frames=10, test_frames=1,
                                          size=(64, 48)), SourceConfig(depth="ignore"))
    calibration, search = calibration_and_search_frames(source, 4, 3)
    names = [f.name for f in source]
    assert [f.name for f in calibration] == [names[i] for i in (0, 3, 6, 9)]
    assert [f.name for f in search] == [names[i] for i in (1, 4, 8)]   # of 1 2 4 5 7 8
    alone = calibration_and_search_frames(source, 4, 0)[0]   # the same, searching or not
    assert [f.name for f in alone] == [f.name for f in calibration]
    assert len(calibration_and_search_frames(source, 8, 8)[1]) == 2   # only 2 left


@needs_avx2
def test_old_calibrations_and_a_float_weight_net_keep_the_weighting_cnn_float32(tmp_path):
    from conftest import make_checkpoint

    from structpose_ros.model.checkpoint import load_checkpoint
    from structpose_ros.model.quantize import (
        FLOAT_MODULES,
        WEIGHT_NET,
        QuantisationError,
        QuantisedMaps,
        calibrate,
    )

    net = load_checkpoint(make_checkpoint(tmp_path / "tiny.pt", 64, 48)).build_network()
    frames = [(torch.rand(1, 3, 48, 64), K)]
    new = calibrate(net, frames)
    assert QuantisedMaps(net, new).weight_net is not None   # format 3: int8 weighting CNN
    floated = calibrate(net, frames, FLOAT_MODULES + (WEIGHT_NET,))
    assert floated["weight_observers"] is None and QuantisedMaps(net, floated).weight_net is None
    old = calibrate(net, frames)
    old["format"] = 1
    del old["float_modules"], old["weight_observers"]
    assert QuantisedMaps(net, old).float_modules == FLOAT_MODULES + (WEIGHT_NET,)
    assert QuantisedMaps(net, old).weight_net is None
    kept = calibrate(net, frames, FLOAT_MODULES + ("layer4",))
    kept["format"] = 2
    assert QuantisedMaps(net, kept).float_modules[-2:] == ("layer4", WEIGHT_NET)
    kept["format"] = 3
    del kept["weight_observers"]
    with pytest.raises(QuantisationError, match="no ranges for the weighting CNN"):
        QuantisedMaps(net, kept)


@needs_avx2
def test_the_int8_weighting_cnn_gives_the_float32_weights_to_within_its_rounding(tmp_path):
    from conftest import make_checkpoint

    from structpose_ros.model.checkpoint import load_checkpoint
    from structpose_ros.model.quantize import QuantisedMaps, calibrate

    net = load_checkpoint(make_checkpoint(tmp_path / "tiny.pt", 64, 48)).build_network().eval()
    images = [torch.rand(1, 3, 48, 64, generator=torch.Generator().manual_seed(i))
              for i in range(4)]
    maps = QuantisedMaps(net, calibrate(net, [(i, K) for i in images[:3]]))
    with torch.no_grad():
        int8 = maps.outputs(images[3], K)
        scene_centred = int8.scene_coords - net.scene_mean.view(1, 3, 1, 1)
        reference = net.weigh(scene_centred, int8.cam_coords)   # float32, the same points
    moved = (int8.weights - reference).abs()
    assert 0 < float(moved.max()) < 0.05


@needs_avx2
def test_int8_is_checked_against_float32_where_the_stored_check_passed(tmp_path, monkeypatch):
    from conftest import make_checkpoint

    import structpose_ros.model.precision as precision
    from structpose_ros.evaluation.quantisation import float32_reference, quantise
    from structpose_ros.model.checkpoint import load_checkpoint
    from structpose_ros.model.quantize import CHECKPOINT_KEY, calibrate
    from structpose_ros.model.relocalizer import Relocalizer

    ckpt = load_checkpoint(make_checkpoint(tmp_path / "tiny.pt", 64, 48))
    frames = [(torch.rand(1, 3, 48, 64), K)]
    ckpt.extra[CHECKPOINT_KEY] = {**calibrate(ckpt.build_network(), frames),
                                  "check": {"passed": True}}
    # auto's choice on a CPU with AVX2 and no bf16 units (an AMX host would take bfloat16)
    monkeypatch.setattr(precision, "cpu_flags", lambda: {"avx2"})
    assert Relocalizer(ckpt, "cpu", log=lambda _m: None).precision == "int8"
    reference = float32_reference(ckpt)
    assert reference.precision == "float32" and reference._int8 is None
    with pytest.raises(ValueError, match="float32 reference, got int8"):
        quantise(Relocalizer(ckpt, "cpu", precision="int8"), [], [None])


def test_an_unknown_float_module_is_a_one_line_error_naming_it(tmp_path, tiny_checkpoint):
    res = subprocess.run([sys.executable, "-m", "structpose_ros.tools.cli", "quantize",
                          str(tiny_checkpoint), str(tmp_path), "--float-modules", "layer9"],
                         capture_output=True, text=True, timeout=300, cwd=REPO)
    assert res.returncode == 1 and "Traceback" not in res.stderr
    assert res.stderr.strip().startswith("structpose quantize: float module 'layer9'")
