"""Training: targets, augmentation, configuration, both stages, resume."""

import os
import shutil
from pathlib import Path

import numpy as np
import pytest
import torch
import yaml
from tiny_scene import TINY, plane_depth, write_tiny_scene

from structpose_ros.core import geometry as g
from structpose_ros.model.checkpoint import load_checkpoint
from structpose_ros.model.kabsch import weighted_kabsch
from structpose_ros.model.network import camera_rays
from structpose_ros.model.precision import cpu_flags
from structpose_ros.tools.options import config_from_args
from structpose_ros.tools.train import add_arguments
from structpose_ros.training import config as tc
from structpose_ros.training import targets as tg
from structpose_ros.training.dataset import GeometryDataset, TrainingData, collate
from structpose_ros.training.distributed import World
from structpose_ros.training.losses import geometry_loss, pose_loss
from structpose_ros.training.sources import FrameSource, SourceConfig, SourceError
from structpose_ros.training.trainer import FROZEN_MODULES, TRUNK_MODULES, Trainer, TrainingError

REPO = __import__("pathlib").Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def scene(tmp_path_factory):
    return write_tiny_scene(tmp_path_factory.mktemp("scene") / "room")


def _link(checkpoint, folder):
    """Hard-link ``checkpoint`` into ``folder``.

    An epoch checkpoint is ~270 MB; a resume only reads it and writes new files beside it.
    """
    os.link(checkpoint, Path(folder) / Path(checkpoint).name)


def _link_or_copy(src, dst):
    """Link a checkpoint, copy any other file (copytree's copy_function).

    A resume rewrites config.yaml and the CSVs in place, so they must not be shared.
    """
    if str(src).endswith(".pt"):
        os.link(src, dst)
    else:
        shutil.copy2(src, dst)
    return dst


def _data(scene, cfg, split="train"):
    return TrainingData(FrameSource(scene, SourceConfig(split=split)), cfg.input_size,
                        progress=False)


def _brute_force_medians(depth, input_size, stride, offset=(0, 0)):
    h0, w0 = depth.shape
    rows, cols = tg.grid_shape(input_size, stride, offset)
    cells = {}
    for r in range(h0):
        for c in range(w0):
            d = depth[r, c]
            if not (np.isfinite(d) and d > 0):
                continue
            x = (c + 0.5) * input_size[0] / w0 + offset[0]
            y = (r + 0.5) * input_size[1] / h0 + offset[1]
            cells.setdefault((int(y // stride), int(x // stride)), []).append(d)
    out = np.zeros((rows, cols), np.float32)
    for (r, c), vals in cells.items():
        if 0 <= r < rows and 0 <= c < cols:
            out[r, c] = np.median(vals)
    return out


def test_block_median_takes_the_median_of_valid_pixels_and_zero_for_empty_cells():
    depth = np.full((16, 32), np.nan, np.float32)   # 32x16 full res -> 16x8 input, 2 cells
    depth[0, 0], depth[3, 5], depth[15, 15], depth[7, 1] = 1.0, 2.0, 3.0, 10.0
    depth[4, 20] = 0.0                               # 0 = invalid too
    out = tg.block_median_depth(depth, (16, 8), 8)
    assert out.shape == (1, 2)
    assert out[0, 0] == pytest.approx(2.5) and out[0, 1] == 0.0


@pytest.mark.parametrize("input_size, stride, offset", [
    ((16, 12), 8, (0, 0)), ((16, 12), 16, (8, 0)), ((16, 12), 16, (8, 8)),
    ((12, 9), 8, (0, 0)), ((20, 15), 16, (0, 8))])
def test_block_median_matches_brute_force_for_regular_and_fractional_blocks(
        input_size, stride, offset):
    rng = np.random.default_rng(3)
    depth = rng.uniform(0.5, 5.0, (48, 64)).astype(np.float32)
    depth[rng.random(depth.shape) < 0.3] = np.nan
    depth[:20, :20] = np.nan                         # one empty region
    np.testing.assert_allclose(tg.block_median_depth(depth, input_size, stride, offset),
                               _brute_force_medians(depth, input_size, stride, offset),
                               rtol=1e-6)


def test_scene_coordinate_targets_give_the_exact_pose_through_kabsch():
    K_full = np.array([[150.0, 0, 63.2], [0, 155.0, 49.1], [0, 0, 1]])
    depth = plane_depth((128, 96), K_full)
    K_in = g.resize_intrinsics(K_full, (128, 96), (64, 48))
    pose = g.make_pose(g.quaternion_to_rotation([0.2, -0.1, 0.4, 0.85]), [0.3, -1.2, 2.0])
    d8 = tg.block_median_depth(depth, (64, 48), 8)
    s8, valid = tg.scene_coordinate_targets(d8, pose, K_in)
    assert valid.all()
    rays = camera_rays(6, 8, torch.from_numpy(K_in)[None].double())[0]
    cam = (torch.from_numpy(d8).double()[None] * rays).reshape(3, -1).T[None]
    R, t, ok = weighted_kabsch(cam, torch.from_numpy(s8).double().reshape(-1, 3)[None],
                               torch.ones(1, 48, dtype=torch.float64))
    assert ok.item()
    np.testing.assert_allclose(g.make_pose(R[0].numpy(), t[0].numpy()), pose, atol=1e-5)


@pytest.mark.parametrize("dx", [-24, -8, 0, 8, 16, 24])
@pytest.mark.parametrize("dy", [-16, 8, 24])
def test_half_resolution_target_of_a_shifted_image_equals_recomputing_it(dx, dy):
    rng = np.random.default_rng(1)
    depth = rng.uniform(0.5, 5.0, (48, 64)).astype(np.float32)
    depth[rng.random(depth.shape) < 0.2] = np.nan
    shifted, _ = tg.shift_grid(depth, dx, dy, fill=np.nan)
    direct = tg.block_median_depth(shifted, (64, 48), 16)
    out, inside = tg.shift_half_grid(tg.half_resolution_phases(depth, (64, 48)),
                                     direct.shape, dx, dy)
    np.testing.assert_array_equal(out[inside], direct[inside])
    assert np.all(direct[~inside] == 0)


def test_shift_augmentation_moves_image_targets_and_principal_point_together(scene):
    cfg = tc.profile("cpu").replace(**TINY, shift_max_px=16, jitter_brightness=0.0,
                                    jitter_contrast=0.0, jitter_saturation=0.0)
    data = _data(scene, cfg)
    plain = GeometryDataset(data, cfg, augment=False)[0]
    aug = GeometryDataset(data, cfg, augment=True)
    for epoch in range(50):
        aug.set_epoch(epoch)
        _, dx, dy = aug.draw(0)
        if dx and dy:
            break
    s = aug[0]
    img, _ = tg.shift_grid(plain["image"].permute(1, 2, 0).numpy(), dx, dy)
    np.testing.assert_array_equal(s["image"].permute(1, 2, 0).numpy(), img)
    np.testing.assert_allclose(s["K"][:2, 2] - plain["K"][:2, 2], [dx, dy])
    sc, inside = tg.shift_grid(plain["scene8"].permute(1, 2, 0).numpy(), dx // 8, dy // 8)
    np.testing.assert_array_equal(s["scene8"].permute(1, 2, 0).numpy(), sc)
    np.testing.assert_array_equal(s["inside8"][0].numpy(), inside)
    assert not inside.all()
    # The shifted depth, unprojected with the shifted K, still lands on the shifted targets.
    a = data.stats.mean_depth
    prox = s["prox8"][0].numpy().astype(np.float64)
    depth = a * (1 - prox) / prox
    valid = (s["valid8"][0] & s["inside8"][0]).numpy()
    pts, _ = g.scene_coordinates(np.where(valid, depth, np.nan), data.prepared(0).pose,
                                 g.output_intrinsics(s["K"].double().numpy(), 8))
    centred = pts - np.asarray(data.stats.scene_mean)
    np.testing.assert_allclose(centred[valid], sc[valid], atol=2e-4)


def test_augmentation_is_deterministic_for_seed_and_epoch(scene):
    cfg = tc.profile("cpu").replace(**TINY)
    data = _data(scene, cfg)
    a, b = GeometryDataset(data, cfg), GeometryDataset(data, cfg)
    a.set_epoch(3)
    b.set_epoch(3)
    assert torch.equal(a[2]["image"], b[2]["image"])
    b.set_epoch(4)
    assert not torch.equal(a[2]["image"], b[2]["image"])


def test_invalid_cells_have_the_papers_zero_targets_unless_the_loss_is_masked(scene):
    cfg = tc.profile("cpu").replace(**TINY)
    data = _data(scene, cfg)
    batch = collate([GeometryDataset(data, cfg, augment=False)[i] for i in range(len(data))])
    invalid = ~batch["valid8"]
    assert invalid.any(), "the synthetic room has windows and screens without depth"
    assert torch.all(batch["prox8"][invalid] == 1.0)
    assert torch.all(batch["scene8"].masked_select(invalid.expand(-1, 3, -1, -1)) == 0.0)
    # A prediction that is perfect on valid cells only has zero masked loss, not unmasked.
    scene = batch["scene8"].clone()
    prox = torch.where(batch["valid8"], batch["prox8"], torch.zeros_like(batch["prox8"]))
    half = batch["prox16"]
    masked = geometry_loss(scene, prox, half, batch, mask=True)
    unmasked = geometry_loss(scene, prox, half, batch, mask=False)
    assert masked.total.item() == pytest.approx(0.0, abs=1e-7)
    assert unmasked.depth.item() > 0.01


def test_pose_loss_masks_failed_alignments_without_nan_gradients():
    R = torch.eye(3, dtype=torch.float64).repeat(2, 1, 1).requires_grad_()
    t = torch.zeros(2, 3, dtype=torch.float64, requires_grad=True)
    R_in = torch.where(torch.tensor([True, False])[:, None, None], R, torch.nan)
    gt = torch.eye(4, dtype=torch.float64).repeat(2, 1, 1)
    gt[:, 0, 3] = 0.5
    loss = pose_loss(R_in, t, torch.tensor([True, False]), gt)
    loss.total.backward()
    assert loss.total.item() == pytest.approx(0.5)
    assert torch.isfinite(R.grad).all() and torch.isfinite(t.grad).all()
    assert torch.all(t.grad[1] == 0) and t.grad[0, 0].item() == -1.0


# ------------------------------------------------------------------------------ config
def test_profiles_file_in_the_repository_matches_the_code():
    assert (REPO / "config" / "train_profiles.yaml").read_text() == tc.profiles_yaml()
    values = yaml.safe_load((REPO / "config" / "train_profiles.yaml").read_text())
    assert tc.from_dict(values["cpu"]) == tc.profile("cpu")


def test_yaml_with_an_unknown_key_is_an_error_naming_it(tmp_path):
    path = tmp_path / "run.yaml"
    path.write_text("profile: cpu\nstage1_epochs: 3\nstage1_epoks: 4\n")
    with pytest.raises(tc.ConfigError, match="stage1_epoks"):
        tc.build_config("paper", path)


def test_flags_override_the_yaml_file_which_overrides_the_profile(tmp_path):
    import argparse

    path = tmp_path / "run.yaml"
    path.write_text("profile: cpu\nstage1_epochs: 3\nbatch_size: 2\n")
    parser = argparse.ArgumentParser()
    add_arguments(parser)
    args = parser.parse_args(["s", "o", "--config", str(path), "--batch-size", "6",
                              "--mask-loss", "--shift-max-px", "8"])
    cfg = config_from_args(args)
    assert (cfg.model.input_width, cfg.stage1_epochs, cfg.batch_size) == (160, 3, 6)
    assert cfg.mask_loss and cfg.shift_max_px == 8
    assert config_from_args(parser.parse_args(["s", "o"])) == tc.TrainConfig()
    with pytest.raises(tc.ConfigError, match="multiple of 8"):
        config_from_args(parser.parse_args(["s", "o", "--shift-max-px", "12"]))


#: A run's OUT_DIR/config.yaml as the versions before ModelConfig and SolverConfig were nested
#: into TrainConfig wrote it (flat keys; the cpu profile with TINY, 1 + 1 epochs, all
#: checkpoints kept). Literal on purpose: the old format, not what the code writes now.
OLD_FLAT_CONFIG_YAML = """\
input_width: 64
input_height: 48
padding_mode: zeros
scene_kernel: 3
seed: 0
batch_size: 2
workers: 0
precision: auto
stage1_epochs: 1
stage1_lr: 0.0003
stage1_schedule: cosine
stage1_lr_step_epochs: 20
stage1_lr_gamma: 0.1
alpha_half_depth: 0.5
mask_loss: false
stage1_time_budget_s: 0.0
stage2_epochs: 1
stage2_lr_weights: 0.001
stage2_lr_other: 1.0e-05
stage2_schedule: cosine
stage2_time_budget_s: 0.0
solver: robust
solver_iterations: 3
solver_scale_m: 0.05
solver_depth_prior: .inf
stage2_through_solver: false
weight_decay: 0.0
grad_clip_norm: 0.0
cosine_floor: 0.01
jitter_brightness: 0.3
jitter_contrast: 0.3
jitter_saturation: 0.3
shift_max_px: 24
shift_stage2: true
rotate_probability: 0.5
rotate_max_deg: 0.0
novel_view_probability: 0.0
novel_view_probability_stage2: 0.0
novel_view_shift_m: 0.3
novel_view_height_m: 0.1
novel_view_yaw_deg: 25.0
novel_view_pitch_deg: 10.0
novel_view_roll_deg: 5.0
keep_checkpoints: 0
save_geometry_model: false
model_storage: float16
cache_frames: true
backbone_weights: ''
"""


def _old_run_config():
    return tc.profile("cpu").replace(**TINY, stage1_epochs=1, stage2_epochs=1,
                                     keep_checkpoints=0)


def test_an_old_flat_config_yaml_still_loads(tmp_path):
    from structpose_ros.model.config import ModelConfig, SolverConfig

    path = tmp_path / "config.yaml"
    path.write_text(OLD_FLAT_CONFIG_YAML)
    cfg = tc.build_config("paper", path)      # what `structpose train --resume` reads
    assert cfg == _old_run_config()
    assert cfg.model == ModelConfig(input_width=64, input_height=48, padding_mode="zeros",
                                    scene_kernel=3)
    assert cfg.solver == SolverConfig("robust", 3, 0.05, float("inf"))
    # The flat dict an old checkpoint's extra holds reads the same.
    assert tc.from_dict(yaml.safe_load(OLD_FLAT_CONFIG_YAML), "old.pt") == cfg
    # What the code writes now is nested, and reads back to the same configuration.
    written = yaml.safe_load(yaml.safe_dump(cfg.to_dict(), sort_keys=False))
    assert written["model"]["input_width"] == 64 and "input_width" not in written
    assert written["solver"] == {"name": "robust", "iterations": 3, "scale_m": 0.05,
                                 "depth_prior": float("inf")}
    assert tc.from_dict(written) == cfg
    # The flat view (describe, the resume check) keeps the old keys and values; fields added
    # since hold their defaults.
    defaults, old, flat = (tc.TrainConfig().to_flat_dict(),
                           yaml.safe_load(OLD_FLAT_CONFIG_YAML), cfg.to_flat_dict())
    sizes = ("scene_channels", "decoder_mid16", "decoder_mid8", "depth_head16_channels",
             "depth_head8_channels", "weight_channels")
    assert {k: flat[k] for k in old} == old
    assert {k: v for k, v in flat.items() if k not in old and k not in sizes} == {
        k: defaults[k] for k in flat if k not in old and k not in sizes}
    assert "  input_width = 64" in cfg.describe() and "  solver = 'robust'" in cfg.describe()


def test_model_fields_are_checked_once_by_model_config():
    from dataclasses import fields

    from structpose_ros.model.config import ModelConfig, SolverConfig

    names = {f.name for f in fields(tc.TrainConfig)}
    assert {"model", "solver"} <= names
    assert names.isdisjoint(f.name for f in fields(ModelConfig))   # no copies of its fields
    assert not {"solver_iterations", "solver_scale_m", "solver_depth_prior"} & names
    cases = {
        "ModelConfig.input_width must be a positive multiple of 8, got 100":
            {"input_width": 100},
        "ModelConfig.input_height must be a positive multiple of 8, got 484":
            {"model": {"input_height": 484}},
        "ModelConfig.scene_kernel must be odd, got 2": {"scene_kernel": 2},
        r"ModelConfig.padding_mode must be one of \('zeros', 'reflect'\), got 'circular'":
            {"model": {"padding_mode": "circular"}},
        r"TrainConfig.solver: solver iterations must be an integer in \[0, 50\], got 99":
            {"solver_iterations": 99},
        "TrainConfig.solver: solver must be one of": {"solver": {"name": "ransac"}},
        "scene_kernel must be an integer, got 'x'": {"scene_kernel": "x"},
        r"unknown model keys \['scene_kernels'\]": {"model": {"scene_kernels": 3}},
        r"input_width is given twice \(input_width and model.input_width\)":
            {"input_width": 64, "model": {"input_width": 64}},
        "model must be a mapping of ModelConfig fields": {"model": 160},
    }
    for message, values in cases.items():
        with pytest.raises(tc.ConfigError, match=message):
            tc.from_dict(values, "run.yaml")
    with pytest.raises(tc.ConfigError, match="TrainConfig.model must be a ModelConfig"):
        tc.TrainConfig(model={"input_width": 64})
    with pytest.raises(ValueError, match="ModelConfig.input_width"):   # before TrainConfig
        tc.TrainConfig(model=ModelConfig(input_width=100))
    model = ModelConfig(input_width=64, input_height=48, scene_kernel=1, padding_mode="reflect")
    cfg = tc.TrainConfig(model=model, solver=SolverConfig("kabsch"))
    assert cfg.model is model and cfg.input_size == (64, 48)
    assert tc.from_dict(cfg.to_dict()) == cfg


def test_profiles_and_yaml_files_accept_the_nested_form_or_the_flat_keys(tmp_path):
    nested, flat = tmp_path / "nested.yaml", tmp_path / "flat.yaml"
    nested.write_text("profile: cpu\nmodel: {input_width: 64, padding_mode: reflect}\n"
                      "solver: {name: kabsch, iterations: 5}\n")
    flat.write_text("profile: cpu\ninput_width: 64\npadding_mode: reflect\nsolver: kabsch\n"
                    "solver_iterations: 5\n")
    a, b = tc.build_config("paper", nested), tc.build_config("paper", flat)
    assert a == b
    # A layer changes only the fields it gives: the cpu profile's input height stays.
    assert a.input_size == (64, 120) and a.model.padding_mode == "reflect"
    assert (a.solver.name, a.solver.iterations, a.solver.scale_m) == ("kabsch", 5, 0.05)
    assert a == tc.profile("cpu").replace(input_width=64, padding_mode="reflect",
                                          solver="kabsch", solver_iterations=5)
    assert a == tc.profile("cpu").replace(model={"input_width": 64, "padding_mode": "reflect"},
                                          solver={"name": "kabsch", "iterations": 5})
    # Flags (flat) over a file's nested values over the profile's nested ones.
    assert tc.build_config("paper", nested, {"input_width": 80}).input_size == (80, 120)
    # The profiles themselves: nested in PROFILES, nested in config/train_profiles.yaml,
    # and the same when written with the flat keys.
    assert tc.PROFILES["cpu"]["model"] == {"input_width": 160, "input_height": 120}
    old_cpu = {k: v for k, v in tc.PROFILES["cpu"].items() if k != "model"} | {
        "input_width": 160, "input_height": 120}
    assert tc.from_dict(old_cpu) == tc.profile("cpu")
    values = yaml.safe_load((REPO / "config" / "train_profiles.yaml").read_text())
    assert values["demo"]["model"]["input_width"] == 160
    assert values["paper"]["solver"]["name"] == "robust"


def test_flags_stay_the_flat_names_for_the_nested_fields():
    import argparse

    from structpose_ros.model.config import ModelConfig, SolverConfig
    from structpose_ros.tools.options import flag_overrides

    parser = argparse.ArgumentParser()
    add_arguments(parser)
    args = parser.parse_args(["s", "o", "--profile", "cpu", "--input-width", "64",
                              "--input-height", "48", "--padding-mode", "reflect",
                              "--scene-kernel", "1", "--solver", "kabsch",
                              "--solver-iterations", "5", "--solver-scale-m", "0.1"])
    assert flag_overrides(args) == {"input_width": 64, "input_height": 48,
                                    "scene_kernel": 1, "padding_mode": "reflect",
                                    "solver": "kabsch", "solver_iterations": 5,
                                    "solver_scale_m": 0.1}
    cfg = config_from_args(args)
    assert cfg.model == ModelConfig(64, 48, scene_kernel=1, padding_mode="reflect")
    assert cfg.solver == SolverConfig("kabsch", 5, 0.1)
    assert cfg.batch_size == 8                    # the rest from the profile
    assert [f.name for f in tc.flag_fields()][:4] == ["input_width", "input_height",
                                                      "scene_channels", "scene_kernel"]
    with pytest.raises(tc.ConfigError, match="ModelConfig.input_width must be a positive "
                                             "multiple of 8"):
        config_from_args(parser.parse_args(["s", "o", "--input-width", "100"]))


# ------------------------------------------------------------------------------ training
def _fixed_batch_loss(net, data, cfg):
    batch = collate([GeometryDataset(data, cfg, augment=False)[i] for i in range(len(data))])
    net.train()
    with torch.no_grad():
        return geometry_loss(*net.maps(batch["image"]), batch).total.item()


def test_a_few_training_steps_lower_the_geometry_loss(scene, tmp_path):
    cfg = tc.profile("cpu").replace(**TINY, stage1_epochs=4, stage2_epochs=0,
                                    stage1_schedule="constant", keep_checkpoints=1,
                                    save_geometry_model=True,
                                    shift_max_px=0, jitter_brightness=0.0,
                                    jitter_contrast=0.0, jitter_saturation=0.0)
    data = _data(scene, cfg)
    trainer = Trainer(cfg, data, tmp_path / "run", progress=False, log=lambda m: None)
    before = _fixed_batch_loss(trainer.build_network(), data, cfg)
    result = trainer.run()
    after_net = load_checkpoint(result.geometry_path).build_network()
    after = _fixed_batch_loss(after_net, data, cfg)
    assert after < 0.9 * before, (before, after)


def test_pose_stage_freezes_batchnorm_and_barely_moves_non_weighting_parameters(scene, tmp_path):
    cfg = tc.profile("cpu").replace(**TINY, stage1_epochs=1, stage2_epochs=2,
                                    stage2_schedule="constant", keep_checkpoints=1,
                                    save_geometry_model=True, model_storage="float32")
    result = Trainer(cfg, _data(scene, cfg), tmp_path / "run", progress=False,
                     log=lambda m: None).run()
    before = load_checkpoint(result.geometry_path).state_dict
    after = load_checkpoint(result.model_path).state_dict
    steps = 2 * (6 // cfg.batch_size)
    moved_weighting, moved_other = 0.0, 0.0
    for name, value in before.items():
        delta = (after[name].double() - value.double()).abs().max().item()
        if "running_" in name or "num_batches_tracked" in name:
            assert delta == 0.0, f"BatchNorm statistic {name} changed in the pose stage"
        elif name.startswith("weight_net."):
            moved_weighting = max(moved_weighting, delta)
        else:
            moved_other = max(moved_other, delta)
    # Adam moves a parameter by at most ~3.2 lr per step; lr 1e-6 outside the weighting CNN.
    assert 0.0 < moved_other <= 3.2 * steps * cfg.stage2_lr_other
    assert moved_weighting > 50 * moved_other


def test_freezing_the_early_layers_stops_them_and_their_statistics_from_that_share_on(
        scene, tmp_path):
    cfg = tc.profile("cpu").replace(**TINY, stage1_epochs=2, stage2_epochs=1,
                                    freeze_early_share=0.5, keep_checkpoints=0,
                                    model_storage="float32")
    result = Trainer(cfg, _data(scene, cfg), tmp_path / "run", progress=False,
                     log=lambda m: None).run()
    halfway = load_checkpoint(tmp_path / "run" / "checkpoints" / "stage1-epoch0001.pt")
    before, after = halfway.state_dict, load_checkpoint(result.model_path).state_dict
    frozen = [k for k in before if k.split(".")[0] in FROZEN_MODULES]
    assert frozen and any("running_mean" in k for k in frozen)
    for name in frozen:   # weights and batch-norm statistics: as after epoch 1 of 2
        assert torch.equal(before[name], after[name]), name
    assert not torch.equal(before["layer2.0.conv1.weight"], after["layer2.0.conv1.weight"])
    with pytest.raises(TrainingError, match="freeze_early_share .*--nproc"):
        Trainer(cfg, _data(scene, cfg), tmp_path / "ranks", progress=False,
                log=lambda m: None, world=World(rank=0, size=2))
    with pytest.raises(tc.ConfigError, match="freeze_early_share must be in"):
        cfg.replace(freeze_early_share=0.0)


def test_a_pose_stage_with_the_trunk_frozen_trains_only_the_decoder_heads_and_weighting(
        scene, tmp_path):
    cfg = tc.profile("cpu").replace(**TINY, stage1_epochs=1, stage2_epochs=1,
                                    stage2_freeze_trunk=True, keep_checkpoints=0,
                                    save_geometry_model=True, model_storage="float32")
    result = Trainer(cfg, _data(scene, cfg), tmp_path / "run", progress=False,
                     log=lambda m: None).run()
    before = load_checkpoint(result.geometry_path).state_dict
    after = load_checkpoint(result.model_path).state_dict
    trunk = [k for k in before if k.split(".")[0] in TRUNK_MODULES]
    assert len(trunk) > 100
    for name in trunk:
        assert torch.equal(before[name], after[name]), name
    for name in ("scene_head.0.weight", "up8.expand.0.weight", "weight_net.0.weight"):
        assert not torch.equal(before[name], after[name]), name


def test_channels_last_training_takes_the_same_steps_as_contiguous_training(scene, tmp_path):
    import csv

    base = tc.profile("cpu").replace(**TINY, stage1_epochs=1, stage2_epochs=1, precision="float32",
                                     keep_checkpoints=0, model_storage="float32")
    runs = {}
    for channels_last in (False, True):
        out = tmp_path / f"run-{channels_last}"
        result = Trainer(base.replace(channels_last=channels_last), _data(scene, base), out,
                         progress=False, log=lambda m: None).run()
        rows = list(csv.DictReader(open(out / "steps.csv")))
        runs[channels_last] = ([float(r["loss"]) for r in rows],
                               load_checkpoint(result.model_path).state_dict)
    (losses, weights), (losses_cl, weights_cl) = runs[False], runs[True]
    assert len(losses) == len(losses_cl) >= 4     # both stages, every step
    # The same forward pass, and after one Adam update the same loss to rounding (later
    # steps drift apart as any rounding does through Adam's normalised updates).
    np.testing.assert_allclose(losses_cl[0], losses[0], rtol=1e-5)
    np.testing.assert_allclose(losses_cl[1], losses[1], rtol=1e-3)
    assert weights_cl.keys() == weights.keys()
    assert all(v.is_contiguous() for v in weights_cl.values())   # loadable by any network


@pytest.mark.e2e
def test_paper_profile_trains_a_few_steps_at_640x480(tmp_path):
    scene = write_tiny_scene(tmp_path / "room", train_frames=2, test_frames=1, size=(640, 480))
    cfg = tc.profile("paper").replace(batch_size=2, stage1_epochs=1, stage2_epochs=1,
                                      keep_checkpoints=1)
    result = Trainer(cfg, _data(scene, cfg), tmp_path / "run", progress=False,
                     log=lambda m: None).run()
    ckpt = load_checkpoint(result.model_path)
    assert ckpt.model_config.input_size == (640, 480)
    np.testing.assert_allclose(ckpt.camera.K, [[525, 0, 319.5], [0, 525, 239.5], [0, 0, 1]])
    rows = list(__import__("csv").DictReader(open(tmp_path / "run" / "steps.csv")))
    assert [(r["stage"], float(r["lr"])) for r in rows] == [("1", 1e-4), ("2", 1e-3)]
    assert all(np.isfinite(float(r["loss"])) for r in rows)


def test_resume_continues_bit_identically(scene, tmp_path):
    cfg = tc.profile("cpu").replace(**TINY, stage1_epochs=2, stage2_epochs=1, keep_checkpoints=0)
    data = _data(scene, cfg)
    quiet = {"progress": False, "log": lambda m: None}
    whole = Trainer(cfg, data, tmp_path / "whole", **quiet).run()
    # An interrupted run: only its first epoch checkpoint survived (the others go: each
    # epoch checkpoint is ~270 MB).
    (tmp_path / "cut" / "checkpoints").mkdir(parents=True)
    shutil.move(tmp_path / "whole" / "checkpoints" / "stage1-epoch0001.pt",
                tmp_path / "cut" / "checkpoints")
    shutil.rmtree(tmp_path / "whole" / "checkpoints")
    resumed = Trainer(cfg.replace(keep_checkpoints=1), data, tmp_path / "cut",
                      **quiet).run(resume=True)
    a = load_checkpoint(whole.model_path).state_dict
    b = load_checkpoint(resumed.model_path).state_dict
    assert a.keys() == b.keys()
    for name in a:
        assert torch.equal(a[name], b[name]), name
    written = (tmp_path / "cut" / "config.yaml").read_text()
    with pytest.raises(Exception, match="different settings"):
        Trainer(cfg.replace(stage1_lr=1e-3), data, tmp_path / "cut", **quiet).run(resume=True)
    assert (tmp_path / "cut" / "config.yaml").read_text() == written  # a refusal leaves it


def test_resume_from_a_complete_geometry_stage_may_change_the_pose_stage(scene, tmp_path):
    cfg = tc.profile("cpu").replace(**TINY, stage1_epochs=1, stage2_epochs=1, keep_checkpoints=0)
    data = _data(scene, cfg)
    quiet = {"progress": False, "log": lambda m: None}
    Trainer(cfg, data, tmp_path / "first", **quiet).run()
    geometry = tmp_path / "first" / "checkpoints" / "stage1-epoch0001.pt"
    (tmp_path / "first" / "checkpoints" / "stage2-epoch0001.pt").unlink()
    (tmp_path / "second" / "checkpoints").mkdir(parents=True)
    _link(geometry, tmp_path / "second" / "checkpoints")
    other = cfg.replace(stage2_lr_other=1e-4, solver="robust", stage2_through_solver=True,
                        keep_checkpoints=1)
    result = Trainer(other, data, tmp_path / "second", **quiet).run(resume=True)
    ckpt = load_checkpoint(result.model_path)
    assert ckpt.extra["solver"]["name"] == "robust"
    rows = list(__import__("csv").DictReader(open(tmp_path / "second" / "epochs.csv")))
    assert [r["stage"] for r in rows] == ["2"]   # only the pose stage ran again
    # A stage-1 setting still may not change.
    (tmp_path / "third" / "checkpoints").mkdir(parents=True)
    _link(geometry, tmp_path / "third" / "checkpoints")
    with pytest.raises(Exception, match="stage1_lr"):
        Trainer(other.replace(stage1_lr=1e-3), data, tmp_path / "third", **quiet).run(
            resume=True)


def test_resume_of_an_old_run_with_a_flat_config_and_checkpoint_still_works(scene, tmp_path):
    from structpose_ros.model.checkpoint import update_extra
    from structpose_ros.tools.cli import main

    cfg = _old_run_config()
    quiet = {"progress": False, "log": lambda m: None}
    Trainer(cfg, _data(scene, cfg), tmp_path / "first", **quiet).run()
    # A changed input size refuses to resume, naming the field, against a nested checkpoint
    # (and below against an old flat one).
    taller = cfg.replace(input_height=56)
    refused = pytest.raises(TrainingError, match=r"different settings: input_height=48 "
                                                 r"\(now 56\); resume with the original")
    with refused:
        Trainer(taller, _data(scene, taller), tmp_path / "first", **quiet).run(resume=True)
    # OUT_DIR as an earlier version left it: a flat config.yaml, a flat config in the
    # checkpoint's training state.
    old_dir = tmp_path / "old"
    (old_dir / "checkpoints").mkdir(parents=True)
    (old_dir / "config.yaml").write_text(OLD_FLAT_CONFIG_YAML)
    old = shutil.move(tmp_path / "first" / "checkpoints" / "stage1-epoch0001.pt",
                      old_dir / "checkpoints")
    shutil.rmtree(tmp_path / "first")   # each epoch checkpoint is ~270 MB
    state = load_checkpoint(old).extra["training"]
    update_extra(old, {"training": {**state, "config": yaml.safe_load(OLD_FLAT_CONFIG_YAML)}})
    assert load_checkpoint(old).extra["training"]["config"]["input_width"] == 64
    spare = shutil.copytree(old_dir, tmp_path / "spare", copy_function=_link_or_copy)
    assert main(["train", str(scene), str(old_dir), "--resume", "--no-progress"]) == 0
    rows = list(__import__("csv").DictReader(open(old_dir / "epochs.csv")))
    assert [r["stage"] for r in rows] == ["2"]   # continued: only the pose stage ran
    assert load_checkpoint(old_dir / "model.pt").model_config.input_size == (64, 48)
    assert yaml.safe_load((old_dir / "config.yaml").read_text())["model"]["input_width"] == 64
    with refused:
        Trainer(taller, _data(scene, taller), spare, **quiet).run(resume=True)


def test_validation_blocks_are_frames_10_and_11_of_every_twenty():
    from structpose_ros.training.sources import in_validation_block

    held = [i for i in range(60) if in_validation_block(i)]
    assert held == [10, 11, 30, 31, 50, 51]


def test_holdout_splits_a_sequence_into_training_and_near_path_validation(tmp_path):
    root = write_tiny_scene(tmp_path / "room", train_frames=64, test_frames=2, size=(64, 48))
    names = {h: [FrameSource(root, SourceConfig(holdout=h)).get(i).name
                 for i in range(len(FrameSource(root, SourceConfig(holdout=h))))]
             for h in ("keep", "exclude", "only")}
    assert names["only"] == [f"seq-01/frame-{i:06d}" for i in (10, 11, 30, 31, 50, 51)]
    assert sorted(names["exclude"] + names["only"]) == sorted(names["keep"])
    assert len(names["keep"]) == 64
    with pytest.raises(SourceError, match="holdout must be one of"):
        SourceConfig(holdout="some")


def test_train_with_holdout_chooses_the_solver_on_the_held_out_blocks(tmp_path, capsys):
    from structpose_ros.tools.cli import main

    root = write_tiny_scene(tmp_path / "room", train_frames=14, test_frames=2, size=(64, 48))
    out = tmp_path / "run"
    assert main(["train", str(root), str(out), "--profile", "cpu", "--input-width", "64",
                 "--input-height", "48", "--batch-size", "4", "--stage1-epochs", "1",
                 "--stage2-epochs", "1", "--keep-checkpoints", "1", "--no-progress",
                 "--holdout", "exclude", "--rotate-max-deg", "10"]) == 0
    text = capsys.readouterr().out
    assert "12 training frames" in text and "chosen on the held-out validation blocks" in text
    extra = load_checkpoint(out / "model.pt").extra
    selection = extra["solver_selection"]
    assert "validation blocks only" in selection["sets"]["validation"]
    assert extra["solver"]["name"] in ("kabsch", "robust")
    assert any("<- chosen" in line for line in selection["table"])
    if "avx2" in cpu_flags():   # int8 calibrated and checked on the same blocks
        assert "checked on 2 near-path validation frames" in text
        assert isinstance(extra["int8_calibration"]["check"]["passed"], bool)


def test_train_with_holdout_but_no_held_out_frames_warns_and_keeps_the_solver(tmp_path,
                                                                             capsys):
    from structpose_ros.tools.cli import main

    root = write_tiny_scene(tmp_path / "room", train_frames=8, test_frames=2, size=(64, 48))
    out = tmp_path / "run"
    assert main(["train", str(root), str(out), "--profile", "cpu", "--input-width", "64",
                 "--input-height", "48", "--batch-size", "4", "--stage1-epochs", "1",
                 "--stage2-epochs", "1", "--keep-checkpoints", "1", "--no-progress",
                 "--holdout", "exclude"]) == 0
    err = capsys.readouterr().err
    assert "warning: the pose solver was not chosen (no validation frames with a pose" in err
    assert "warning: no calibrated confidence was fitted" in err
    if "avx2" in cpu_flags():
        assert "warning: int8 was not calibrated (no posed near-path validation frame" in err
    extra = load_checkpoint(out / "model.pt").extra
    assert extra["solver"]["name"] == "robust"       # the configured default, kept
    assert "confidence" not in extra


@pytest.mark.e2e
def test_bfloat16_training_runs_both_stages_and_lowers_the_loss_like_float32(scene, tmp_path):
    cfg = tc.profile("cpu").replace(**TINY, stage1_epochs=4, stage2_epochs=1,
                                    stage1_schedule="constant", keep_checkpoints=1,
                                    save_geometry_model=True, shift_max_px=0,
                                    jitter_brightness=0.0, jitter_contrast=0.0,
                                    jitter_saturation=0.0, precision="bfloat16")
    data = _data(scene, cfg)
    lines: list[str] = []
    trainer = Trainer(cfg, data, tmp_path / "run", progress=False, log=lines.append)
    assert trainer.precision == "bfloat16" and "training precision bfloat16" in lines[0]
    before = _fixed_batch_loss(trainer.build_network(), data, cfg)
    result = trainer.run()
    after = _fixed_batch_loss(load_checkpoint(result.geometry_path).build_network(), data, cfg)
    assert after < 0.9 * before, (before, after)
    assert result.epochs == {1: 4, 2: 1}


def test_float16_training_off_cuda_is_refused_by_name(scene, tmp_path):
    cfg = tc.profile("cpu").replace(**TINY, precision="float16")
    with pytest.raises(TrainingError, match="TrainConfig.precision: precision float16 runs on "
                                            "CUDA only"):
        Trainer(cfg, _data(scene, cfg), tmp_path / "run", progress=False, log=lambda m: None)
    with pytest.raises(tc.ConfigError, match="TrainConfig.precision must be one of"):
        tc.profile("cpu").replace(precision="int8")


def test_a_map_update_starts_from_the_old_map_keeps_its_frame_and_checks_forgetting(
        tmp_path, capsys):
    from structpose_ros.tools.cli import main

    old_room = write_tiny_scene(tmp_path / "day1", train_frames=14, test_frames=2, size=(64, 48))
    new_room = write_tiny_scene(tmp_path / "day2", train_frames=12, test_frames=2,
                                size=(64, 48), seed=5)
    small = ["--profile", "cpu", "--input-width", "64", "--input-height", "48", "--batch-size",
             "4", "--stage1-epochs", "1", "--stage2-epochs", "1", "--keep-checkpoints", "1",
             "--no-progress"]
    assert main(["train", str(old_room), str(tmp_path / "old"), *small]) == 0
    old = load_checkpoint(tmp_path / "old" / "model.pt")
    capsys.readouterr()
    assert main(["train", str(new_room), str(tmp_path / "new"), *small, "--init-from",
                 str(tmp_path / "old" / "model.pt")]) == 0
    text = capsys.readouterr().out
    assert f"weights and scene statistics from {tmp_path / 'old' / 'model.pt'}" in text
    assert "the old map's near-path validation blocks (2 frames of" in text
    new = load_checkpoint(tmp_path / "new" / "model.pt")
    assert new.scene_mean == old.scene_mean and new.mean_depth == old.mean_depth
    trained_on = new.extra["training_summary"]["scene_statistics"]   # targets centred on it
    assert tuple(trained_on["scene_mean"]) == old.scene_mean
    update = new.extra["map_update"]
    assert update["old_source"] == str(old_room) and update["frames"] == 2
    assert not torch.equal(new.state_dict["weight_net.0.weight"],
                           old.state_dict["weight_net.0.weight"])   # it was trained on
    bigger = [*small[:2], "--input-width", "80", "--input-height", "64", *small[6:]]
    assert main(["train", str(new_room), str(tmp_path / "bad"), *bigger, "--init-from",
                 str(tmp_path / "old" / "model.pt")]) == 1
    err = capsys.readouterr().err
    assert "its network differs from this config's (input_width 64 there, 80 here" in err


def test_white_balance_and_gamma_jitter_change_colour_only_when_enabled():
    from structpose_ros.training.dataset import jitter_colour

    rgb = np.random.default_rng(0).integers(0, 256, (12, 16, 3), dtype=np.uint8)

    def run(**kw):
        rng = np.random.default_rng(7)
        return jitter_colour(rgb, rng, 0.3, 0.3, 0.3, **kw), rng.random()

    plain, after_plain = run()
    wb, after_wb = run(white_balance=0.3)
    assert after_wb != after_plain   # two gains drawn, only when enabled
    ratio = wb / np.maximum(plain, 1e-6)
    keep = (plain > 0.05) & (plain < 0.7)   # away from 0 and from clipping
    for c in (0, 2):   # red and blue scaled by one gain each, green untouched
        assert np.ptp(ratio[..., c][keep[..., c]]) < 1e-4
        assert 0.7 - 1e-6 <= ratio[..., c][keep[..., c]].mean() <= 1.3 + 1e-6
    np.testing.assert_array_equal(wb[..., 1], plain[..., 1])
    g, _ = run(gamma=0.5)
    exponent = np.log(g[keep]) / np.log(plain[keep])
    assert np.ptp(exponent) < 1e-3 and 1 / 1.5 - 1e-6 <= exponent.mean() <= 1.5 + 1e-6
    np.testing.assert_array_equal(run(white_balance=0.3)[0], wb)   # deterministic
    with pytest.raises(tc.ConfigError, match="jitter_white_balance must be < 1"):
        tc.profile("cpu").replace(jitter_white_balance=1.0)


def test_shading_jitter_scales_each_pixel_by_a_smooth_gain_in_its_range():
    from structpose_ros.training.dataset import jitter_colour, shading_field

    field = shading_field(np.random.default_rng(3), 160, 120, 0.5)
    assert field.shape == (120, 160, 1) and field.dtype == np.float32   # one gain per pixel
    field = field[..., 0]
    assert 1 / 1.5 - 1e-6 <= field.min() and field.max() <= 1.5 + 1e-6
    assert np.ptp(field) > 0.1   # it varies over the view ...
    assert np.abs(np.diff(np.log(field), axis=1)).max() < 2 * np.log(1.5) / 79 + 1e-6
    assert np.abs(np.diff(np.log(field), axis=0)).max() < 2 * np.log(1.5) / 59 + 1e-6
    rgb = np.random.default_rng(0).integers(0, 256, (120, 160, 3), dtype=np.uint8)
    plain = jitter_colour(rgb, np.random.default_rng(7), 0.3, 0.3, 0.3)
    shaded = jitter_colour(rgb, np.random.default_rng(7), 0.3, 0.3, 0.3, shading=0.5)
    rng = np.random.default_rng(7)
    rng.uniform(size=3)   # brightness, contrast, saturation: drawn first, as always
    gain = shading_field(rng, 160, 120, 0.5)   # the same gain for the three channels
    unclipped = plain < 1.0
    assert shaded.dtype == np.float32
    np.testing.assert_allclose(shaded[unclipped], np.clip(plain * gain, 0, 1)[unclipped],
                               atol=1e-6)
    for shading, draws in ((0.0, 3), (0.5, 3 + 9)):   # the 3 x 3 grid only when enabled
        used, expected = np.random.default_rng(7), np.random.default_rng(7)
        jitter_colour(rgb, used, 0.3, 0.3, 0.3, gamma=0.5, shading=shading)
        expected.uniform(size=draws + 1)   # ... and the power after it
        assert used.random() == expected.random()


def test_a_crop_keeps_each_cells_own_targets_and_moves_the_principal_point(scene):
    from structpose_ros.training.dataset import crop_batch, crop_offset

    cfg = tc.profile("cpu").replace(**TINY)
    data = _data(scene, cfg)
    batch = collate([GeometryDataset(data, cfg, augment=False)[i] for i in range(2)])
    crop = crop_batch(batch, 16, 16, 32, 32)
    assert crop["image"].shape[-2:] == (32, 32)
    torch.testing.assert_close(crop["image"], batch["image"][..., 16:48, 16:48])
    for key in ("scene8", "prox8", "valid8", "inside8"):
        torch.testing.assert_close(crop[key], batch[key][..., 2:6, 2:6])
    for key in ("prox16", "valid16", "inside16"):
        torch.testing.assert_close(crop[key], batch[key][..., 1:3, 1:3])
    torch.testing.assert_close(crop["K"][:, :2, 2], batch["K"][:, :2, 2] - 16)
    torch.testing.assert_close(crop["pose"], batch["pose"])
    with pytest.raises(ValueError, match="not on the 1/16 grid"):
        crop_batch(batch, 8, 0, 32, 32)
    rng = np.random.default_rng(0)
    offsets = {crop_offset(64, 48, (32, 32), rng) for _ in range(200)}
    assert offsets == {(x, y) for x in (0, 16, 32) for y in (0, 16)}


def test_warmup_rises_linearly_from_the_floor_then_the_schedule_runs_over_the_rest():
    from structpose_ros.training.trainer import lr_factor

    cfg = tc.profile("cpu").replace(stage1_warmup=0.2)
    f = [lr_factor("cosine", p, 0, cfg, 10, cfg.stage1_warmup) for p in (0.0, 0.1, 0.2, 0.6, 1.0)]
    assert f == pytest.approx([0.01, 0.505, 1.0, 0.505, 0.01])
    assert lr_factor("cosine", 0.5, 0, cfg, 10) == pytest.approx(0.505)   # no warmup


@pytest.mark.parametrize("fields, words", [
    ({"stage1_crop_width": 24, "stage1_crop_height": 32}, "multiples of 16"),
    ({"stage1_crop_width": 80, "stage1_crop_height": 32}, "within the input size"),
    ({"stage1_warmup": 1.0}, "stage1_warmup must be in [0, 1)"),
])
def test_crops_off_the_grid_or_outside_the_image_and_a_whole_stage_of_warmup_are_refused(
        fields, words):
    with pytest.raises(tc.ConfigError, match=__import__("re").escape(words)):
        tc.profile("cpu").replace(**TINY, stage1_crop_share=0.5, **fields)


@pytest.mark.parametrize("fields, words", [
    ({"stage1_low_res_width": 36, "stage1_low_res_height": 24}, "multiples of 8 below"),
    ({"stage1_low_res_width": 64, "stage1_low_res_height": 48}, "multiples of 8 below"),
    ({"stage1_low_res_width": 80, "stage1_low_res_height": 24}, "multiples of 8 below"),
    ({"stage1_low_res_width": 32, "stage1_low_res_height": 24, "stage1_low_res_share": 1.0},
     "stage1_low_res_share must be in [0, 1)"),
    ({"stage1_low_res_width": 32, "stage1_low_res_height": 24, "stage1_crop_share": 0.5,
      "stage1_crop_width": 32, "stage1_crop_height": 32}, "cannot both be set"),
])
def test_a_low_resolution_size_off_the_grid_not_smaller_or_with_crops_is_refused(fields, words):
    with pytest.raises(tc.ConfigError, match=__import__("re").escape(words)):
        tc.profile("cpu").replace(**{"stage1_low_res_share": 0.5, **TINY, **fields})


def test_frames_at_a_low_resolution_are_prepared_as_at_that_input_size_and_shift_as_far(scene):
    cfg = tc.profile("cpu").replace(**TINY, shift_max_px=16)
    data = TrainingData(FrameSource(scene, SourceConfig(split="train")), cfg.input_size,
                        progress=False, extra_sizes=((32, 24),))
    low = data.at_size((32, 24))
    direct = _data(scene, cfg.replace(input_width=32, input_height=24))
    assert low.input_size == (32, 24) and len(low) == len(data) and low.stats == data.stats
    np.testing.assert_array_equal(low.K_input, direct.K_input)
    for a, b in zip(low.frames, direct.frames, strict=True):
        np.testing.assert_array_equal(a.rgb, b.rgb)
        np.testing.assert_array_equal(a.scene8, b.scene8)
        np.testing.assert_array_equal(a.depth8, b.depth8)
    assert data.frames[0].rgb.shape == (48, 64, 3)   # the input size's frames are untouched
    assert data.at_size((48, 32)).frames[1].rgb.shape == (32, 48, 3)   # read once more
    assert list(GeometryDataset(data, cfg).shifts) == [-16, -8, 0, 8, 16]
    assert list(GeometryDataset(low, cfg).shifts) == [-8, 0, 8]


def test_pose_epochs_after_the_first_train_on_the_frames_of_largest_pose_loss(scene, tmp_path):
    with pytest.raises(tc.ConfigError, match=r"stage2_hard_share must be in \(0, 1\]"):
        tc.profile("cpu").replace(stage2_hard_share=0.0)
    cfg = tc.profile("cpu").replace(**TINY, stage1_epochs=1, stage2_epochs=3,
                                    stage2_hard_share=0.5, keep_checkpoints=0)
    orders: list[tuple[int, list[int], list[int]]] = []

    class Spy(Trainer):
        def _epoch_order(self, stage, epoch, n):
            order = super()._epoch_order(stage, epoch, n)
            if stage == 2:
                ranked = np.argsort(-self.frame_pose_loss, kind="stable")
                orders.append((epoch, order.tolist(), ranked[:3].tolist()))
            return order

    data = _data(scene, cfg)
    trainer = Spy(cfg, data, tmp_path / "run", progress=False, log=lambda m: None)
    trainer.run()
    assert len(data) == 6 and [len(order) for _, order, _ in orders] == [6, 3, 3]
    for _, order, top in orders[1:]:
        assert sorted(order) == sorted(top)   # the 3 of largest loss after the epoch before
    assert np.isfinite(trainer.frame_pose_loss).all()   # epoch 1 trained on every frame
    rows = __import__("csv").DictReader(open(tmp_path / "run" / "epochs.csv"))
    assert [int(r["steps"]) for r in rows if r["stage"] == "2"] == [3, 1, 1]
    state = load_checkpoint(tmp_path / "run" / "checkpoints" / "stage2-epoch0003.pt").extra
    np.testing.assert_array_equal(state["training"]["frame_pose_loss"], trainer.frame_pose_loss)


def test_stage1_trains_on_low_resolution_frames_for_its_share_then_at_the_input_size(
        scene, tmp_path):
    cfg = tc.profile("cpu").replace(**TINY, stage1_epochs=4, stage2_epochs=1,
                                    stage1_low_res_width=32, stage1_low_res_height=24,
                                    stage1_low_res_share=0.5, keep_checkpoints=1)
    seen: list[tuple[int, tuple[int, ...], tuple[int, ...]]] = []

    class Spy(Trainer):
        def step(self, model, net, opt, stage, batch):
            seen.append((stage, tuple(batch["image"].shape[-2:]),
                         tuple(batch["scene8"].shape[-2:])))
            return super().step(model, net, opt, stage, batch)

    data = TrainingData(FrameSource(scene, SourceConfig(split="train")), cfg.input_size,
                        progress=False, extra_sizes=cfg.extra_input_sizes)
    Spy(cfg, data, tmp_path / "run", progress=False, log=lambda m: None).run()
    stage1 = [shapes for stage, *shapes in seen if stage == 1]
    half = len(stage1) // 2
    assert {tuple(s) for s in stage1[:half]} == {((24, 32), (3, 4))}
    assert {tuple(s) for s in stage1[half:]} == {((48, 64), (6, 8))}
    assert {(img, grid) for stage, img, grid in seen if stage == 2} == {((48, 64), (6, 8))}


def test_stage1_trains_on_crops_for_its_crop_share_then_on_whole_images(scene, tmp_path):
    cfg = tc.profile("cpu").replace(**TINY, stage1_epochs=4, stage2_epochs=1,
                                    stage1_crop_width=32, stage1_crop_height=32,
                                    stage1_crop_share=0.5, keep_checkpoints=1)
    seen: list[tuple[int, tuple[int, ...]]] = []

    class Spy(Trainer):
        def step(self, model, net, opt, stage, batch):
            seen.append((stage, tuple(batch["image"].shape[-2:])))
            return super().step(model, net, opt, stage, batch)

    Spy(cfg, _data(scene, cfg), tmp_path / "run", progress=False, log=lambda m: None).run()
    stage1 = [shape for stage, shape in seen if stage == 1]
    half = len(stage1) // 2
    assert set(stage1[:half]) == {(32, 32)} and set(stage1[half:]) == {(48, 64)}
    assert {shape for stage, shape in seen if stage == 2} == {(48, 64)}
