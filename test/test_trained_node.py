"""What needs a trained model: the quality gate on wrong images, covariance calibration.

The model comes from ``STRUCTPOSE_TRAINED_RUN`` (a ``structpose demo --out`` folder: it holds
``train/model.pt`` and ``bags/room_seq-0{1..4}.mcap``, seq-03 and seq-04 held out from
training) or, without it, from a short run made here: a small synthetic scene, its bags and
``structpose train --profile demo`` (12 + 4 epochs, about 16 minutes on 2 cores).
"""

import os
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from ros_support import REPO, ros_env, unique_namespace

from structpose_ros.bag.frames import read_frames
from structpose_ros.evaluation.covariance_fit import covariance_coverage
from structpose_ros.model.relocalizer import Relocalizer
from structpose_ros.node.config import DEFAULT_MIN_QUALITY
from structpose_ros.node.relocalize import READY_TEXT
from structpose_ros.tools.processes import NodeProcess, ros_args

pytestmark = pytest.mark.slow


def _structpose(*args):
    res = subprocess.run([sys.executable, "-m", "structpose_ros.tools.cli", *args], cwd=REPO,
                         capture_output=True, text=True, timeout=1200)
    assert res.returncode == 0, res.stdout[-3000:] + res.stderr[-3000:]


@pytest.fixture(scope="module")
def trained(tmp_path_factory):
    given = os.environ.get("STRUCTPOSE_TRAINED_RUN")
    root = Path(given) if given else tmp_path_factory.mktemp("trained")
    model = root / "train" / "model.pt"
    bags = {k: root / "bags" / f"room_seq-0{k}.mcap" for k in (3, 4)}
    if not given:
        _structpose("make-scene", str(root / "room"), "--seed", "0", "--train-frames", "150",
                    "--test-frames", "60", "--train-sequences", "2", "--test-sequences", "2")
        _structpose("convert", str(root / "room"), str(root / "bags"), "--split", "test",
                    "--no-progress")
        from structpose_ros.tools.demo import STAGE1_BUDGET_S, STAGE2_BUDGET_S

        _structpose("train", str(root / "room"), str(root / "train"), "--profile", "demo",
                    "--split", "train", "--no-progress", "--stage1-time-budget-s",
                    str(STAGE1_BUDGET_S), "--stage2-time-budget-s", str(STAGE2_BUDGET_S))
    assert model.is_file() and all(b.is_file() for b in bags.values()), root
    return {"model": model, "calib_bag": bags[3], "test_bag": bags[4]}


def test_covariance_95_ellipsoid_holds_80_to_99_percent_of_the_test_frames(trained):
    # Two-fold cross-validation over the two held-out sequences: fit k on one, count on the
    # other, pool the counts. Frames the model never saw in training are what matters.
    from structpose_ros.evaluation.calibration import collect, fit

    rel = Relocalizer(trained["model"], "cpu")
    seqs = [collect(rel, [trained[k]], DEFAULT_MIN_QUALITY, progress=False)
            for k in ("calib_bag", "test_bag")]
    assert min(len(s) for s in seqs) >= 20, [len(s) for s in seqs]
    inside = {"position": 0.0, "rotation": 0.0}
    lines = []
    for fit_data, check_data in ((seqs[0], seqs[1]), (seqs[1], seqs[0])):
        pos, rot = fit(fit_data, check_data)
        inside["position"] += pos.check_coverage * pos.check_frames
        inside["rotation"] += rot.check_coverage * rot.check_frames
        lines.append(f"k_pos {pos.scale:.3g} -> {pos.check_coverage:.1%} of {pos.check_frames}, "
                     f"k_rot {rot.scale:.3g} -> {rot.check_coverage:.1%}")
    total = sum(len(s) for s in seqs)
    share = {k: v / total for k, v in inside.items()}
    # the residual spread shrunk by 1/N (N = 300 cells), as independent errors would give
    shrunk = covariance_coverage(seqs[1].position_errors, seqs[1].position_covs / 300.0)
    print(f"\n95% ellipsoid, 2-fold over held-out sequences ({'; '.join(lines)}): position "
          f"{share['position']:.1%}, rotation {share['rotation']:.1%} of {total} frames; "
          f"a 1/N covariance: {shrunk:.1%}")
    assert 0.80 <= share["position"] <= 0.99
    assert shrunk < 0.80


def _render_other_scene(K, size):
    from structpose_ros.datasets.synthetic import camera_path, make_room, render_view

    room = make_room(9999)
    pose = camera_path(room, np.random.default_rng(1), 5)[2]
    rgb, _ = render_view(room, pose, K, size)
    return rgb


def test_wrong_images_score_below_min_quality_and_publish_no_pose(trained, tmp_path):
    from structpose_ros.msgs.stamps import stamp_to_ns
    from structpose_ros.tools.ros_client import RelocalizeClient

    frames = list(read_frames(trained["test_bag"]))
    K, size = frames[0].K, (frames[0].width, frames[0].height)
    rng = np.random.default_rng(0)
    wrong = {
        "black": np.zeros((size[1], size[0], 3), np.uint8),
        "noise": rng.integers(0, 256, (size[1], size[0], 3), dtype=np.uint8),
        "other_scene": _render_other_scene(K, size),
    }
    rel = Relocalizer(trained["model"], "cpu")
    offline = {k: rel.predict(img, K).quality for k, img in wrong.items()}
    good = {i: rel.predict(frames[i].rgb, K).quality for i in range(0, len(frames), 10)}
    print(f"\nquality of wrong images {offline}; of test frames "
          f"{sorted(round(q, 3) for q in good.values())}; min_quality {DEFAULT_MIN_QUALITY}")
    env = ros_env()
    ns = unique_namespace("trained")
    proc = NodeProcess.python_module(
        "structpose_ros.node.main",
        ros_args({"model_path": str(trained["model"]), "device": "cpu", "qos": "reliable"},
                 {"image": "image", "camera_info": "camera_info"}, ns),
        tmp_path / "node.log", env, cwd=REPO)
    client = None
    try:
        proc.wait_ready(READY_TEXT, 120)
        client = RelocalizeClient(f"{ns}/relocalize", f"{ns}/image", f"{ns}/camera_info",
                                  client_name="trained_client")
        client.wait_connected(30)
        stamp = 1_800_000_000_000_000_000
        for k, img in wrong.items():
            stamp += 1_000_000
            before = client.wait_diagnostics(lambda d: True, 5)
            processed = int(before.get("frames_processed", 0))
            client.send_frame(img, K, stamp, frames[0].frame_id)
            after = client.wait_diagnostics(
                lambda d, n=processed: int(d["frames_processed"]) > n, 30)
            assert int(after["frames_low_quality"]) == int(before.get("frames_low_quality",
                                                                      0)) + 1, k
            time.sleep(0.3)
            assert client.wait_stamp("pose", stamp, 0.5) is None, f"{k} image was posed"
        # a real frame of the scene still gets its pose
        best = max(good, key=good.get)
        stamp += 1_000_000
        client.send_frame(frames[best].rgb, K, stamp, frames[0].frame_id)
        msg = client.wait_stamp("pose", stamp, 30)
        assert msg is not None and stamp_to_ns(msg.header.stamp) == stamp
    finally:
        if client is not None:
            client.close()
        proc.stop()
    assert all(q < DEFAULT_MIN_QUALITY for q in offline.values()), offline
    assert max(good.values()) >= DEFAULT_MIN_QUALITY


def test_measured_depth_does_not_lose_on_held_out_frames(trained):
    """RGB-D against RGB on the same frames (the gain is printed; see README, "RGB-D input").

    How much measured depth gains depends on which branch limits the model: on the full
    benchmark's model (depth-limited) it cut the validation median by a third; a short demo
    model is limited by its scene coordinates as much, and gains little. It must not lose.
    """
    from structpose_ros.core.geometry import pose_errors

    reloc = Relocalizer(trained["model"], device="cpu")
    errors: dict[str, list[float]] = {"rgb": [], "rgbd": []}
    for frame in read_frames(trained["test_bag"], depth="required"):
        for mode, depth in (("rgb", None), ("rgbd", frame.depth_m)):
            pred = reloc.predict(frame.rgb, frame.K, depth=depth)
            errors[mode].append(float(pose_errors(pred.pose_cam_to_world,
                                                  frame.pose_cam_to_world)[0]))
    rgb, rgbd = np.median(errors["rgb"]), np.median(errors["rgbd"])
    print(f"median position error over {len(errors['rgb'])} held-out frames: RGB {rgb:.3f} m, "
          f"RGB-D {rgbd:.3f} m")
    assert rgbd <= 1.05 * rgb
