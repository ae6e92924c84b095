"""The rclpy-free parts of the node's robot-stack behaviour, and its command line.

The consistency gate, the automatic initial-pose rule, the trigger requests, the diagnostics
level, the bounded CameraInfo cache, stamp pairing, parameter-name checks, absurd intrinsics,
measured depth in Relocalizer.predict, and ``relocalize --help`` / bad ROS arguments.
"""

import subprocess
import sys
import threading
import time
from collections import Counter

import numpy as np
import pytest
from ros_support import REPO

from structpose_ros.core.gate import ConsistencyGate, GateConfig
from structpose_ros.core.geometry import make_pose
from structpose_ros.msgs.checks import FrameRejected, check_camera_info
from structpose_ros.msgs.types import CameraInfo
from structpose_ros.node.config import PARAMETERS, help_text, unknown_parameters
from structpose_ros.node.health import ERROR, OK, WARN, HealthInput, health
from structpose_ros.node.initial_pose import AutoInitialPose, TriggerRequests, auto_refusal
from structpose_ros.node.runtime import BoundedCache, StampedStore


def pose(x, yaw_deg=0.0):
    c, s = np.cos(np.radians(yaw_deg)), np.sin(np.radians(yaw_deg))
    return make_pose(np.array([[c, -s, 0], [s, c, 0], [0, 0, 1.0]]), np.array([x, 0.0, 0.0]))


def test_gate_off_passes_everything():
    gate = ConsistencyGate(GateConfig("off"))
    assert all(gate.check(pose(x))[0] for x in (0, 5, -3))


def test_consecutive_gate_needs_k_agreeing_poses_and_stops_a_lone_outlier():
    gate = ConsistencyGate(GateConfig("consecutive", 0.3, 10.0, 3))
    got = [gate.check(pose(x))[0] for x in (0.0, 0.05, 0.1, 0.15, 4.0, 0.2, 0.25, 0.3)]
    # first two wait; the outlier at 4 m and the two after it (their window holds it) wait
    assert got == [False, False, True, True, False, False, False, True]


def test_odom_gate_follows_odometry_and_refuses_a_jump_it_does_not_explain():
    gate = ConsistencyGate(GateConfig("odom", 0.3, 10.0, 3, drift=0.1))
    for x in (0.0, 0.0, 0.0):
        gate.check(pose(x), pose(x))
    assert gate.check(pose(1.0), pose(1.0))[0]           # odometry moved 1 m: agrees
    ok, why = gate.check(pose(5.0), pose(1.1))           # 4 m teleport
    assert not ok and "odometry" in why
    assert gate.check(pose(1.2), pose(1.2))[0]           # back to consistent
    ok, _ = gate.check(pose(1.3, yaw_deg=30), pose(1.3))  # turned 30 deg, odometry says no
    assert not ok


def test_odom_gate_replaces_a_wrong_anchor_after_k_consistent_poses():
    gate = ConsistencyGate(GateConfig("odom", 0.3, 10.0, 3))
    for _ in range(3):
        gate.check(pose(9.0), pose(0.0))   # a wrong start, consistent with itself
    results = [gate.check(pose(0.0), pose(0.0))[0] for _ in range(3)]
    assert results == [False, False, True]  # the true poses take over after k


def test_gate_refuses_bad_settings():
    with pytest.raises(ValueError, match="gate mode"):
        GateConfig("maybe")
    with pytest.raises(ValueError, match="thresholds"):
        GateConfig("odom", position_m=0.0)


def test_automatic_initial_pose_rule_period_quality_and_disagreement_in_the_same_frame():
    rule = AutoInitialPose(period_s=30, min_quality=0.3, disagreement_m=0.5,
                           disagreement_deg=15, estimate_max_age_s=10)
    here = pose(1.0)
    assert auto_refusal(rule, 100.0, None, 0.5, here, "map", None) == ""
    assert "period" in auto_refusal(rule, 100.0, 80.0, 0.5, here, "map", None)
    assert "quality" in auto_refusal(rule, 100.0, None, 0.2, here, "map", None)
    assert "agrees" in auto_refusal(rule, 100.0, None, 0.5, here, "map", (99.0, pose(1.2), "map"))
    assert auto_refusal(rule, 100.0, None, 0.5, here, "map", (99.0, pose(2.0), "map")) == ""
    assert auto_refusal(rule, 100.0, None, 0.5, here, "map", (99.0, pose(1.0, 20), "map")) == ""
    stale = (80.0, pose(1.0), "map")
    assert auto_refusal(rule, 100.0, None, 0.5, here, "map", stale) == ""
    # an estimate in another map's frame (a map set) says nothing about this one
    assert auto_refusal(rule, 100.0, None, 0.5, here, "map_b", (99.0, pose(1.0), "map_a")) == ""
    assert "agrees" in auto_refusal(rule, 100.0, None, 0.5, here, "map_b",
                                    (99.0, pose(1.0), "map_b"))


def test_trigger_requests_are_fulfilled_only_by_frames_that_arrive_after_the_call():
    reqs = TriggerRequests()
    req = reqs.open(10.0, 15.0)
    assert not reqs.pending(9.9) and reqs.pending(10.1)
    assert reqs.fulfil("old frame", 9.9) == 0
    waiter = threading.Thread(target=req.wait, args=(5.0,))
    waiter.start()
    assert reqs.fulfil("published", 10.1) == 1
    waiter.join(1)
    assert req.success and req.message == "published" and not reqs.pending(11.0)
    late = reqs.open(20.0, 25.0)
    reqs.fulfil_none("inactive")
    assert not late.success and late.message == "inactive"
    late.finish(True, "too late")  # the first answer stands
    assert not late.success


def _health(**kw):
    base = dict(now=100.0, started=0.0, last_frame=99.9, last_publish=99.5,
                refused_since_publish=Counter(), qualities_since_publish=(),
                rejected_since_report=0, model_failed="", camera_mismatch="")
    return health(HealthInput(**{**base, **kw}), no_frames_s=5.0, no_pose_s=10.0)


def test_diagnostics_levels():
    assert _health() == (OK, "ok")
    level, msg = _health(last_frame=None, now=6.0, last_publish=None)
    assert level == ERROR and "since the start" in msg
    assert _health(last_frame=90.0)[0] == ERROR
    assert _health(model_failed="RuntimeError: boom") == (ERROR,
                                                          "the model failed: RuntimeError: boom")
    level, msg = _health(last_publish=80.0, refused_since_publish=Counter(low_quality=40,
                                                                          inconsistent=2),
                         qualities_since_publish=(0.01, 0.03, 0.02))
    assert level == WARN and "low_quality 40, inconsistent 2" in msg
    assert "quality median 0.020, max 0.030" in msg
    assert _health(rejected_since_report=3)[0] == WARN
    assert _health(camera_mismatch="fx differs")[0] == WARN


def test_camera_info_cache_keeps_the_most_recently_used():
    cache = BoundedCache(2)
    cache.put("a", 1)
    cache.put("b", 2)
    assert cache.get("a") == 1
    cache.put("c", 3)  # evicts b, the least recently used
    assert cache.get("b") is None and cache.get("a") == 1 and len(cache) == 2
    assert cache.evicted == 1
    for i in range(20_000):
        cache.put(f"id{i}", i)
    assert len(cache) == 2 and cache.evicted == 20_001


def test_stamped_store_pairs_the_nearest_stamp_within_tolerance_and_waits_for_a_late_one():
    store = StampedStore(5)
    store.add(1_000, "a")
    store.add(2_000, "b")
    assert store.nearest(1_900, 200) == (2_000, "b")
    assert store.nearest(5_000, 200) is None
    threading.Timer(0.05, store.add, args=(5_050, "late")).start()
    t0 = time.monotonic()
    assert store.nearest(5_000, 100, wait_s=1.0) == (5_050, "late")
    assert time.monotonic() - t0 < 0.5
    t0 = time.monotonic()
    assert store.nearest(1_500, 100, wait_s=1.0) is None  # newer ones exist: no waiting
    assert time.monotonic() - t0 < 0.1


def test_near_miss_parameter_names_are_errors_and_others_warnings():
    errors, warnings = unknown_parameters(["min_qualty", "model_path", "use_sim_time",
                                           "qos_overrides./image.reliability", "amcl_alpha1"])
    assert errors == ["unknown parameter 'min_qualty': did you mean 'min_quality'?"]
    assert warnings == ["parameter 'amcl_alpha1' is not one of this node's (ignored)"]


def _info(K, w=640, h=480):
    info = CameraInfo()
    info.width, info.height, info.k, info.d = w, h, list(np.ravel(K)), [0.0] * 5
    return info


@pytest.mark.parametrize("field,value", [("cx", -1e6), ("fx", 1e300), ("fy", 1e-3),
                                         ("cy", 5000.0)])
def test_absurd_intrinsics_are_refused_with_a_short_reason(field, value):
    K = np.array([[525.0, 0, 320], [0, 525.0, 240], [0, 0, 1]])
    index = {"fx": (0, 0), "fy": (1, 1), "cx": (0, 2), "cy": (1, 2)}[field]
    K[index] = value
    with pytest.raises(FrameRejected) as err:
        check_camera_info(_info(K), 640, 480, "cam")
    assert err.value.reason == "camera_info" and field in str(err.value)
    assert len(str(err.value)) < 160


def test_plausible_intrinsics_pass():
    for K in ([[525.0, 0, 320], [0, 525.0, 240], [0, 0, 1]],     # Kinect
              [[150.0, 0, 330], [0, 150.0, 250], [0, 0, 1]],     # ~130 deg wide angle
              [[8000.0, 0, 320], [0, 8000.0, 240], [0, 0, 1]]):  # telephoto
        check_camera_info(_info(np.array(K)), 640, 480, "cam")


def test_measured_depth_replaces_the_prediction_where_valid_only(tiny_checkpoint):
    from structpose_ros.core.geometry import output_intrinsics
    from structpose_ros.model.relocalizer import InputError, Relocalizer

    reloc = Relocalizer(tiny_checkpoint, device="cpu")
    rng = np.random.default_rng(0)
    rgb = rng.integers(0, 256, (120, 160, 3), dtype=np.uint8)
    K = reloc.camera.K
    plain = reloc.predict(rgb, K)
    depth = np.full((240, 320), 2.5, np.float32)  # twice the size, same field of view
    depth[:, :160] = np.nan                       # left half invalid
    depth[0:16, 160:176] = 0.0                    # one more invalid cell (0 = invalid)
    pred = reloc.predict(rgb, K, depth=depth)
    h, w = pred.depth_m.shape
    rays = np.linalg.inv(output_intrinsics(pred.K_input, 8)) @ np.stack(
        [*np.meshgrid(np.arange(w), np.arange(h)), np.ones((h, w))]).reshape(3, -1)
    z = pred.cam_coords[..., 2]
    np.testing.assert_allclose(z[:, w // 2 + 1:], 2.5, rtol=1e-6)
    np.testing.assert_allclose(pred.cam_coords[:, :w // 2], plain.cam_coords[:, :w // 2],
                               rtol=1e-6)
    np.testing.assert_allclose(z[0, w // 2], plain.cam_coords[0, w // 2, 2], rtol=1e-6)
    np.testing.assert_allclose(pred.cam_coords.reshape(-1, 3).T[:, w // 2 + 1::w],
                               (rays * 2.5)[:, w // 2 + 1::w], rtol=1e-5)
    np.testing.assert_array_equal(pred.network_weights, plain.network_weights)
    assert pred.measured_depth_share == pytest.approx((h * w / 2 - 1) / (h * w))
    assert not np.allclose(pred.pose_cam_to_world, plain.pose_cam_to_world)
    with pytest.raises(InputError, match="aspect"):
        reloc.predict(rgb, K, depth=np.ones((100, 100), np.float32))
    with pytest.raises(InputError, match="float array"):
        reloc.predict(rgb, K, depth=np.ones((120, 160), np.uint16))


def _relocalize(*args, timeout=60):
    return subprocess.run([sys.executable, "-m", "structpose_ros.node.main", *args],
                          capture_output=True, text=True, timeout=timeout, cwd=REPO)


def test_help_lists_every_parameter_with_its_default_and_exits_0():
    res = _relocalize("--help", timeout=20)
    assert res.returncode == 0, res.stderr
    for spec in PARAMETERS:
        assert f"  {spec.name} (default {spec.default!r}" in res.stdout
    assert res.stdout.strip() == help_text().strip()
    assert "FATAL" not in res.stdout + res.stderr


def test_an_empty_parameter_value_and_a_near_miss_name_are_one_line_errors():
    from ros_support import ros_env

    env = ros_env()
    for args, text in ((["-p", "model_path:="], "ROS arguments do not parse"),
                       (["-p", "model_path:=x.pt", "-p", "min_qualty:=0.9"],
                        "did you mean 'min_quality'")):
        res = subprocess.run([sys.executable, "-m", "structpose_ros.node.main", "--ros-args",
                              *args], capture_output=True, text=True, timeout=60, cwd=REPO,
                             env=env)
        out = res.stdout + res.stderr
        assert res.returncode == 1 and text in out and "Traceback" not in out, out
