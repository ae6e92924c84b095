"""Checkpoints: round trip, safe loading, and clear errors on mismatches."""

import os
import pickle

import pytest
import torch

from structpose_ros.model.checkpoint import CheckpointError, load_checkpoint


def test_checkpoint_round_trip_keeps_weights_statistics_and_camera(tiny_checkpoint):
    ckpt = load_checkpoint(tiny_checkpoint)
    assert ckpt.model_config.input_size == (160, 120)
    assert ckpt.scene_mean == pytest.approx((0.5, -0.2, 1.0))
    assert ckpt.mean_depth == pytest.approx(2.0)
    assert ckpt.camera.K[0, 0] == pytest.approx(525.0 / 4)
    assert ckpt.camera.distortion_model == "plumb_bob"
    assert ckpt.extra == {"note": "test"}
    net = ckpt.build_network()
    raw = torch.load(tiny_checkpoint, weights_only=True)
    for k, v in net.state_dict().items():
        assert torch.equal(v, raw["state_dict"][k])
    assert net.scene_mean.tolist() == pytest.approx([0.5, -0.2, 1.0])


class _Exploit:
    def __reduce__(self):
        return (os.system, (f"touch {self.marker}",))


def test_checkpoint_refuses_pickle_that_runs_code(tmp_path):
    marker = tmp_path / "pwned"
    exploit = _Exploit()
    exploit.marker = marker
    path = tmp_path / "evil.pt"
    torch.save({"format": "structpose_ros.checkpoint", "payload": exploit}, path)
    with pytest.raises(CheckpointError, match="refused to load"):
        load_checkpoint(path)
    assert not marker.exists()
    # A plain pickle (not a torch zip file) with the same payload is refused too.
    plain = tmp_path / "evil.pkl"
    plain.write_bytes(pickle.dumps(exploit))
    with pytest.raises(CheckpointError):
        load_checkpoint(plain)
    assert not marker.exists()


def _rewrite(path, tmp_path, **changes):
    raw = torch.load(path, weights_only=True)
    raw.update(changes)
    out = tmp_path / "changed.pt"
    torch.save(raw, out)
    return out


def test_checkpoint_mismatches_are_clear_errors(tiny_checkpoint, tmp_path):
    raw = torch.load(tiny_checkpoint, weights_only=True)
    cases = {
        "format_version 99": {"format_version": 99},
        r"input_size \[320, 240\] disagrees": {"input_size": [320, 240]},
        "unknown ModelConfig keys": {"model_config": {**raw["model_config"], "extra_layer": 3}},
        r"state_dict does not fit model_config: scene_head.0.weight has shape \[256, 128, 3, "
        r"3\], the model config needs \[64, 128, 3, 3\]":
            {"model_config": {**raw["model_config"], "scene_channels": 64}},
        "mean_depth must be > 0": {"mean_depth": -1.0},
        "not a structpose_ros checkpoint": {"format": "something else"},
    }
    for message, change in cases.items():
        path = _rewrite(tiny_checkpoint, tmp_path, **change)
        with pytest.raises(CheckpointError, match=message):
            load_checkpoint(path).build_network()


def test_checkpoint_truncated_file_is_a_clear_error(tiny_checkpoint, tmp_path):
    data = tiny_checkpoint.read_bytes()
    cut = tmp_path / "cut.pt"
    cut.write_bytes(data[: len(data) // 2])
    with pytest.raises(CheckpointError, match="not a readable checkpoint"):
        load_checkpoint(cut)
    with pytest.raises(CheckpointError, match="does not exist"):
        load_checkpoint(tmp_path / "missing.pt")


def test_checkpoint_format_name_is_stable_across_module_moves():
    # checkpoints written before the package was laid out in layers carry this name; the
    # module's path may change, the format's name may not
    from structpose_ros.model.checkpoint import FORMAT

    assert FORMAT == "structpose_ros.checkpoint"


def test_numpy_values_in_extra_come_back_as_plain_numbers(tiny_checkpoint):
    import numpy as np

    from structpose_ros.model.checkpoint import load_checkpoint, update_extra

    update_extra(tiny_checkpoint, {"fit": {"ece": np.float64(0.25), "n": np.int64(3),
                                           "bins": np.arange(3), "pair": (np.float32(1.5), 2)}})
    fit = load_checkpoint(tiny_checkpoint).extra["fit"]   # weights_only=True: no numpy
    assert fit == {"ece": 0.25, "n": 3, "bins": [0, 1, 2], "pair": (1.5, 2)}
    assert type(fit["ece"]) is float and type(fit["n"]) is int
