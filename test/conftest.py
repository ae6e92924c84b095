"""Shared test set-up: quiet OpenMP spin-waits on the 2-core machines, common paths."""

import os
import shutil
from pathlib import Path

# Must be set before torch is imported: on 2 threads OpenMP spin-waits stall tiny ops ~15 ms.
os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")

import pytest  # noqa: E402

#: The 30 real 7-Scenes frames (read in place; never copied into the repository).
SAMPLE_DIR = Path(os.environ.get(
    "STRUCTPOSE_7SCENES_SAMPLE",
    Path(__file__).resolve().parents[2] / "shared" / "data" / "7scenes-redkitchen-sample"))


@pytest.fixture(scope="session")
def sample() -> Path:
    """The real 7-Scenes sample folder; the test is skipped, saying why, without it."""
    if not (SAMPLE_DIR / "TrainSplit.txt").is_file():
        reason = (f"7-Scenes sample frames not found at {SAMPLE_DIR} "
                  "(set STRUCTPOSE_7SCENES_SAMPLE)")
        print(reason)
        pytest.skip(reason)
    return SAMPLE_DIR

@pytest.fixture(scope="module", autouse=True)
def _module_temp_folders_removed(request, tmp_path_factory):
    """What a module's fixtures put in the temporary folder goes when the module passed.

    (pytest removes a passing test's tmp_path at once, tmp_path_retention_policy, but the
    module fixtures' folders, checkpoints of ~90 MB and trained runs, only at the end of the
    session.)
    """
    base = tmp_path_factory.getbasetemp()
    before, failed = set(base.iterdir()), request.session.testsfailed
    yield
    if request.session.testsfailed == failed:
        for path in set(base.iterdir()) - before:
            shutil.rmtree(path, ignore_errors=True)


def make_checkpoint(path: Path, width: int = 160, height: int = 120, seed: int = 0,
                    weight_bias: float | None = None, extra: dict | None = None) -> Path:
    """Save an untrained (seeded) network as a checkpoint: real file, real loader.

    Stored as model.pt is (large tensors in float16, ~46 MB instead of ~91 MB: the suite's
    three workers hold several at once on CI machines with little disk). ``weight_bias``
    sets the weighting CNN's output bias: +5 trusts every cell (weights ~1), -5 almost none
    (~0.007), so of two such maps the first has the higher quality on any frame. ``extra``
    goes into the checkpoint's ``extra`` beside a note.
    """
    import numpy as np
    import torch

    from structpose_ros.core.camera import CameraModel
    from structpose_ros.core.geometry import resize_intrinsics
    from structpose_ros.model.checkpoint import save_checkpoint
    from structpose_ros.model.config import ModelConfig
    from structpose_ros.model.network import StructPoseNet

    torch.manual_seed(seed)
    net = StructPoseNet(ModelConfig(input_width=width, input_height=height))
    net.set_scene_statistics([0.5, -0.2, 1.0], 2.0)
    if weight_bias is not None:
        with torch.no_grad():
            net.weight_net[-1].bias.fill_(weight_bias)
    K = resize_intrinsics(np.array([[525.0, 0, 320], [0, 525.0, 240], [0, 0, 1]]),
                          (640, 480), (width, height))
    return save_checkpoint(path, net, CameraModel(K, width, height),
                           extra={"note": "test", **(extra or {})}, half=True)


#: The second map's scene frame in its own frame ``map_floor2`` (x y z qx qy qz qw).
MAP_SITE_OFFSET = [0.5, -1.0, 3.0, 0.0, 0.0, 0.7071068, 0.7071068]


def make_map_site(root: Path, broken: bool = False) -> Path:
    """A map set file ``root/site.yaml`` of untrained maps; returns ``root``.

    ``unsure`` (weights ~0.007, in the default frame), with ``broken`` a map ``gone`` whose
    checkpoint is missing, and ``sure`` (weights ~1, in ``map_floor2`` at
    :data:`MAP_SITE_OFFSET`, calibrated covariance factors stored), which has the higher
    quality on any frame.
    """
    root.mkdir(parents=True, exist_ok=True)
    make_checkpoint(root / "sure.pt", weight_bias=5.0,
                    extra={"covariance_scale": {"robust": {"position": 2.0, "rotation": 3.0}}})
    make_checkpoint(root / "unsure.pt", weight_bias=-5.0)
    (root / "site.yaml").write_text(
        "maps:\n  - {name: unsure, model: unsure.pt}\n"
        + ("  - {name: gone, model: missing.pt}\n" if broken else "")
        + f"  - {{name: sure, model: sure.pt, frame_id: map_floor2, scene_to_map: "
          f"{MAP_SITE_OFFSET}}}\n")
    return root


@pytest.fixture
def tiny_checkpoint(tmp_path: Path) -> Path:
    """An untrained 160x120 checkpoint file."""
    return make_checkpoint(tmp_path / "tiny.pt")


# A tiny checkpoint and its Relocalizer for the node tests (one per module; modules that need
# another checkpoint define their own ``checkpoint`` fixture).
@pytest.fixture(scope="module")
def checkpoint(tmp_path_factory):
    return make_checkpoint(tmp_path_factory.mktemp("ckpt") / "tiny.pt")


@pytest.fixture(scope="module")
def relocalizer(checkpoint):
    from structpose_ros.model.relocalizer import Relocalizer

    return Relocalizer(checkpoint, device="cpu")
