"""The node in a robot stack, over real DDS.

The Trigger service, automatic initial poses, depth input, the consistency gate,
diagnostics levels, the CameraInfo race, the lifecycle and shutdown. Every peer is a real
rclpy node in this process (:class:`RelocalizeClient`) talking to the node in a process of
its own.
"""

import signal
import sys
import threading
import time

import numpy as np
import pytest
from ros_support import REPO, ros_env, unique_namespace
from test_node import IMAGE, INFO, assert_pose_matches, make_client, start_node, textured_image

from structpose_ros.msgs.stamps import stamp_to_ns
from structpose_ros.node.relocalize import READY_TEXT
from structpose_ros.tools.processes import NodeProcess, ros_args

DEPTH = "depth"  # the node's own name, not remapped here


@pytest.fixture(scope="module")
def stack_node(tmp_path_factory, checkpoint):
    """A node with depth, a short trigger timeout and short diagnostics limits."""
    from geometry_msgs.msg import PoseWithCovarianceStamped

    tmp = tmp_path_factory.mktemp("stack")
    ns = unique_namespace("stack")
    proc, ns = start_node(tmp, checkpoint, "stack", ns=ns, depth=True,
                          initial_pose_topic=f"{ns}/initialpose", initial_pose_timeout_s=2.0,
                          diagnostics_no_frames_s=2.0, diagnostics_no_pose_s=2.0,
                          camera_info_cache_size=8, log_throttle=0.2)
    client = make_client(ns)
    client.subscribe(PoseWithCovarianceStamped, f"{ns}/initialpose")
    yield proc, client, ns
    client.close()
    assert proc.stop() == 0, proc.output[-3000:]


class FrameStream:
    """Sends one frame every ``period`` s in a thread, with wall-clock stamps."""

    def __init__(self, client, rgb, K, frame_id="cam_optical", period=0.1):
        self.client, self.rgb, self.K, self.frame_id, self.period = client, rgb, K, frame_id, period
        self.stamps: list[int] = []
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)

    def _run(self):
        while not self._stop.is_set():
            stamp = time.time_ns()
            self.client.send_frame(self.rgb, self.K, stamp, self.frame_id)
            self.stamps.append(stamp)
            self._stop.wait(self.period)

    def __enter__(self):
        self._thread.start()
        return self

    def __exit__(self, *exc):
        self._stop.set()
        self._thread.join(5)


def trigger(client, ns, timeout=10.0):
    from std_srvs.srv import Trigger

    return client.call(Trigger, f"{ns}/relocalize/trigger_initial_pose", Trigger.Request(),
                       timeout)


def set_param(client, ns, name, value):
    from rcl_interfaces.srv import SetParameters
    from rclpy.parameter import Parameter

    req = SetParameters.Request()
    req.parameters = [Parameter(name, value=value).to_parameter_msg()]
    res = client.call(SetParameters, f"{ns}/relocalize/set_parameters", req, 10)
    assert res is not None and res.results[0].successful, res


def level(client):
    d = client.diagnostics()
    return int(d["_level"]) if d else None


def test_diagnostics_say_error_while_no_image_has_arrived(stack_node):
    _, client, _ = stack_node
    d = client.wait_diagnostics(lambda d: d["_level"] == "2", 10)
    assert d["_level"] == "2", d
    assert "no image for" in d["_message"] and "since the start" in d["_message"]


def test_trigger_with_frames_flowing_publishes_exactly_one_initial_pose(stack_node,
                                                                         relocalizer):
    proc, client, ns = stack_node
    rgb, K = textured_image(160, 120, 1), relocalizer.camera.K
    with FrameStream(client, rgb, K):
        time.sleep(0.5)
        res = trigger(client, ns)
        time.sleep(1.0)  # frames keep passing: still one message only
    assert res is not None and res.success, res
    assert "published on" in res.message and "quality" in res.message
    msgs = client.messages(f"{ns}/initialpose")
    assert len(msgs) == 1, [m.header.stamp for _, m in msgs]
    msg = msgs[0][1]
    # What AMCL and robot_localization require of it:
    assert msg.header.frame_id == "map"
    cov = np.array(msg.pose.covariance).reshape(6, 6)
    assert np.isfinite(cov).all() and (np.diag(cov) > 0).all()
    np.testing.assert_allclose(cov, cov.T)
    assert stamp_to_ns(msg.header.stamp) <= time.time_ns()
    p, o = msg.pose.pose.position, msg.pose.pose.orientation
    assert np.isfinite([p.x, p.y, p.z]).all()
    assert abs(np.linalg.norm([o.x, o.y, o.z, o.w]) - 1) < 1e-9
    pose = client.wait_stamp("pose_with_covariance", stamp_to_ns(msg.header.stamp), 5)
    assert pose is not None and pose.pose.pose == msg.pose.pose


def test_trigger_with_only_bad_frames_fails_naming_the_reason(stack_node, relocalizer):
    proc, client, ns = stack_node
    before = len(client.messages(f"{ns}/initialpose"))
    set_param(client, ns, "min_quality", 1.0)
    try:
        with FrameStream(client, textured_image(160, 120, 2), relocalizer.camera.K):
            t0 = time.monotonic()
            res = trigger(client, ns)
            waited = time.monotonic() - t0
            d = client.wait_diagnostics(lambda d: d["_level"] == "1"
                                        and "no pose published" in d["_message"], 5)
    finally:
        set_param(client, ns, "min_quality", 0.0)
    assert res is not None and not res.success
    assert "low_quality" in res.message and "within 2 s" in res.message, res.message
    assert 1.9 < waited < 5.0
    assert len(client.messages(f"{ns}/initialpose")) == before
    # honest diagnostics: frames arrive, none published -> WARN with reasons and quality
    assert "refused low_quality" in d["_message"] and "quality median" in d["_message"], d


def test_trigger_without_frames_says_no_image_arrived(stack_node):
    _, client, ns = stack_node
    res = trigger(client, ns)
    assert res is not None and not res.success and "no image arrived" in res.message


def test_the_trigger_service_ends_its_thread_before_its_node_is_destroyed():
    ros_env()
    import rclpy
    from std_srvs.srv import Trigger

    from structpose_ros.node.trigger import TriggerService

    host = rclpy.create_node("trigger_host", namespace=unique_namespace("trigger"))
    calls = []

    def handler(request, response):
        calls.append(threading.current_thread().name)
        response.success, response.message = True, "served"
        return response

    service = TriggerService(host, handler)
    try:
        client = host.create_client(Trigger, service.name)
        assert client.wait_for_service(timeout_sec=10)
        future = client.call_async(Trigger.Request())
        rclpy.spin_until_future_complete(host, future, timeout_sec=10)
        assert future.result().message == "served" and calls == ["relocalize-trigger"]
        helper = service.node.get_name()
        service.destroy()
        assert not service._thread.is_alive()   # joined, then the helper node destroyed
        deadline = time.monotonic() + 10   # the graph learns of the destroyed node over DDS
        while helper in host.get_node_names():
            assert time.monotonic() < deadline, "the helper node was not destroyed"
            time.sleep(0.05)
    finally:
        host.destroy_node()


def test_measured_depth_reaches_the_pose_and_frames_without_depth_fall_back(stack_node,
                                                                             relocalizer):
    _, client, ns = stack_node
    rgb, K = textured_image(160, 120, 3), relocalizer.camera.K
    depth = np.full((60, 80), 1.7, np.float32)  # any size, same field of view
    depth[:20, :30] = np.nan  # holes keep the prediction
    before = client.wait_diagnostics(lambda d: "frames_rgb_only" in d or True, 5)
    topic = f"{ns}/{DEPTH}"
    cases = [("32FC1", 1_700_000_100_000_000_000, True), ("16UC1", 1_700_000_101_000_000_000,
                                                         True),
             ("none", 1_700_000_102_000_000_000, False)]
    for encoding, stamp, with_depth in cases:
        if with_depth:
            client.send_depth(depth, stamp + 3_000_000, "cam_optical", topic, encoding)
        client.send_frame(rgb, K, stamp, "cam_optical")
        msg = client.wait_stamp("pose", stamp, 20)
        assert msg is not None, encoding
        expected = relocalizer.predict(rgb, K, depth=depth if with_depth else None)
        assert_pose_matches(msg.pose, expected.pose_cam_to_world, atol=1e-5)
    rgb_only = relocalizer.predict(rgb, K).pose_cam_to_world
    assert np.abs(expected.pose_cam_to_world - rgb_only).max() < 1e-9
    assert np.abs(relocalizer.predict(rgb, K, depth=depth).pose_cam_to_world
                  - rgb_only).max() > 1e-3  # the measured depth changes the pose
    d = client.wait_diagnostics(
        lambda d: int(d.get("frames_rgbd", 0)) - int(before.get("frames_rgbd", 0)) == 2
        and int(d.get("frames_rgb_only", 0)) - int(before.get("frames_rgb_only", 0)) >= 1, 5)
    assert int(d["frames_rgbd"]) - int(before.get("frames_rgbd", 0)) == 2, d


def test_an_image_that_arrives_before_its_camera_info_still_gets_a_pose(stack_node,
                                                                        relocalizer):
    _, client, _ = stack_node
    rgb, K = textured_image(160, 120, 5), relocalizer.camera.K
    stamp = time.time_ns()
    client.send_image(rgb, stamp, "late_camera")
    time.sleep(0.05)
    client.send_camera_info(K, 160, 120, stamp, "late_camera")
    assert client.wait_stamp("pose", stamp, 20) is not None


def test_camera_info_cache_is_bounded_and_counts_evictions(stack_node, relocalizer):
    _, client, _ = stack_node
    for i in range(30):
        client.send_camera_info(relocalizer.camera.K, 160, 120, time.time_ns(), f"cam_{i}")
        time.sleep(0.02)  # a burst overflows the subscription's keep-last-10 queue
    d = client.wait_diagnostics(lambda d: int(d.get("camera_info_evicted", 0)) >= 22, 10)
    assert d["camera_info_frame_ids"] == "8" and int(d["camera_info_evicted"]) >= 22, d


def test_diagnostics_are_ok_while_poses_are_published(stack_node, relocalizer):
    _, client, _ = stack_node
    with FrameStream(client, textured_image(160, 120, 1), relocalizer.camera.K):
        d = client.wait_diagnostics(lambda d: d["_level"] == "0", 10)
    assert d["_level"] == "0" and d["_message"] == "ok", d


@pytest.mark.e2e  # a timed sequence of DDS messages: run alone, not beside other workers
def test_gate_and_automatic_initial_pose(tmp_path, checkpoint, relocalizer):
    """Gate odom (k=3) and the automatic initial pose.

    The first poses wait for agreement, odometry that disagrees stops them; the automatic
    mode publishes at most once per period and not when the robot's estimate agrees.
    """
    from geometry_msgs.msg import PoseWithCovarianceStamped
    from nav_msgs.msg import Odometry

    ns = unique_namespace("gate")
    proc, ns = start_node(tmp_path, checkpoint, "gate", ns=ns, gate="odom", log_throttle=0.0,
                          gate_consecutive=3, gate_position_m=0.3, initial_pose_auto=True,
                          initial_pose_period_s=2.0, initial_pose_min_quality=0.0,
                          robot_pose_topic=f"{ns}/amcl_pose",
                          initial_pose_topic=f"{ns}/initialpose")
    client = make_client(ns)
    try:
        client.subscribe(PoseWithCovarianceStamped, f"{ns}/initialpose")
        rgb, K = textured_image(160, 120, 1), relocalizer.camera.K
        stamps = [1_700_000_200_000_000_000 + i * 100_000_000 for i in range(3)]
        for s in stamps:
            client.send_frame(rgb, K, s, "cam_optical")
            time.sleep(0.3)
        assert client.wait_stamp("pose", stamps[2], 10) is not None
        assert [client.wait_stamp("pose", s, 0.1) for s in stamps[:2]] == [None, None]
        d = client.wait_diagnostics(lambda d: d["rejected_inconsistent"] == "2", 5)
        assert d["rejected_inconsistent"] == "2", d
        auto = client.messages(f"{ns}/initialpose")
        assert len(auto) == 1  # first consistent pose, no robot estimate yet

        # odometry says the robot stood still but at +300 ms 2 m away: that frame, whose pose
        # is the same as the others', is refused
        odom_pub = client.publisher(Odometry, f"{ns}/odom")
        for k, x in enumerate([0.0, 0.0, 2.0, 0.0, 0.0], start=1):
            s = stamps[2] + k * 100_000_000
            odom = Odometry()
            odom.header.stamp.sec, odom.header.stamp.nanosec = divmod(s, 1_000_000_000)
            odom.header.frame_id, odom.child_frame_id = "odom", "base_link"
            odom.pose.pose.position.x = x
            odom.pose.pose.orientation.w = 1.0
            odom_pub.publish(odom)
        time.sleep(0.3)
        for s in (stamps[2] + 100_000_000, stamps[2] + 300_000_000):
            client.send_frame(rgb, K, s, "cam_optical")
            time.sleep(0.4)
        assert client.wait_stamp("pose", stamps[2] + 100_000_000, 10) is not None
        assert client.wait_stamp("pose", stamps[2] + 300_000_000, 1.0) is None
        assert "odometry" in proc.output

        # the robot's estimate agrees: no automatic initial pose even after the period
        time.sleep(2.0)
        est = PoseWithCovarianceStamped()
        last = client.messages("pose_with_covariance")[-1][1]
        est.header = last.header
        est.pose.pose = last.pose.pose
        client.publisher(PoseWithCovarianceStamped, f"{ns}/amcl_pose").publish(est)
        time.sleep(0.3)
        s = stamps[2] + 400_000_000
        client.send_frame(rgb, K, s, "cam_optical")
        assert client.wait_stamp("pose", s, 10) is not None
        assert len(client.messages(f"{ns}/initialpose")) == 1
        # ... and disagrees: one more
        est.pose.pose.position.x += 3.0
        client.publisher(PoseWithCovarianceStamped, f"{ns}/amcl_pose").publish(est)
        time.sleep(0.3)
        s = stamps[2] + 500_000_000
        client.send_frame(rgb, K, s, "cam_optical")
        assert client.wait_stamp("pose", s, 10) is not None
        assert client.wait_for(f"{ns}/initialpose",
                               lambda m: stamp_to_ns(m.header.stamp) == s, 5) is not None
        assert len(client.messages(f"{ns}/initialpose")) == 2
    finally:
        client.close()
        assert proc.stop() == 0, proc.output[-3000:]


def _params_and_client(checkpoint, ns):
    """The node parameters of the process tests and a client in namespace ``ns``."""
    from structpose_ros.tools.ros_client import RelocalizeClient

    params = {"model_path": str(checkpoint), "device": "cpu", "qos": "reliable",
              "min_quality": 0.0}
    return params, RelocalizeClient(f"{ns}/relocalize", f"{ns}/{IMAGE}", f"{ns}/{INFO}",
                                    client_name=f"client_{ns.strip('/')}")


def _lifecycle_call(client, ns, transition=None, succeeds=True):
    from lifecycle_msgs.msg import Transition
    from lifecycle_msgs.srv import ChangeState, GetState

    if transition is not None:
        req = ChangeState.Request()
        req.transition = Transition(id=transition)
        res = client.call(ChangeState, f"{ns}/relocalize/change_state", req, 30)
        assert res is not None and res.success == succeeds, (transition, res)
    state = client.call(GetState, f"{ns}/relocalize/get_state", GetState.Request(), 10)
    return state.current_state.label


def test_lifecycle_transitions_gate_subscribing_and_publishing(tmp_path, checkpoint,
                                                               relocalizer):
    from lifecycle_msgs.msg import Transition

    env = ros_env()
    ns = unique_namespace("life")
    params, client = _params_and_client(checkpoint, ns)
    proc = NodeProcess([sys.executable, "-c", "import sys; from structpose_ros.node.main "
                        "import main_lifecycle; sys.exit(main_lifecycle())",
                        *ros_args(params, {"image": IMAGE, "camera_info": INFO}, ns)],
                       tmp_path / "life.log", env, cwd=REPO)
    rgb, K = textured_image(160, 120, 1), relocalizer.camera.K
    try:
        proc.wait_ready("unconfigured", 60)
        assert _lifecycle_call(client, ns) == "unconfigured"
        # a transition the state does not have fails, and the node stays up in its state
        for invalid in (Transition.TRANSITION_ACTIVATE, Transition.TRANSITION_DEACTIVATE):
            assert _lifecycle_call(client, ns, invalid, succeeds=False) == "unconfigured"
        assert proc.alive() and "is not available in state 'unconfigured'" in proc.output
        assert _lifecycle_call(client, ns, Transition.TRANSITION_CONFIGURE) == "inactive"
        assert _lifecycle_call(client, ns, Transition.TRANSITION_CONFIGURE,
                               succeeds=False) == "inactive"
        assert "configured" in proc.output and client.image_pub.get_subscription_count() == 0
        assert _lifecycle_call(client, ns, Transition.TRANSITION_ACTIVATE) == "active"
        client.wait_connected(30)
        stamp = time.time_ns()
        client.send_frame(rgb, K, stamp, "cam_optical")
        assert client.wait_stamp("pose", stamp, 20) is not None
        assert _lifecycle_call(client, ns, Transition.TRANSITION_DEACTIVATE) == "inactive"
        time.sleep(0.5)
        assert client.image_pub.get_subscription_count() == 0
        stamp = time.time_ns()
        client.send_frame(rgb, K, stamp, "cam_optical")
        assert client.wait_stamp("pose", stamp, 2) is None
        assert _lifecycle_call(client, ns, Transition.TRANSITION_CLEANUP) == "unconfigured"
        assert _lifecycle_call(client, ns, Transition.TRANSITION_CONFIGURE) == "inactive"
        assert _lifecycle_call(client, ns, Transition.TRANSITION_ACTIVATE) == "active"
        client.wait_connected(30)
        stamp = time.time_ns()
        client.send_frame(rgb, K, stamp, "cam_optical")
        assert client.wait_stamp("pose", stamp, 20) is not None
    finally:
        client.close()
        assert proc.stop() == 0, proc.output[-3000:]


@pytest.mark.e2e
def test_shutdown_on_sigint_and_sigterm_takes_under_2_s_ten_times(tmp_path, checkpoint,
                                                                   relocalizer):
    env = ros_env()
    ns = unique_namespace("stop")
    params, client = _params_and_client(checkpoint, ns)
    times = []
    try:
        with FrameStream(client, textured_image(160, 120, 1), relocalizer.camera.K,
                         period=0.05):
            for i in range(10):
                proc = NodeProcess.python_module(
                    "structpose_ros.node.main",
                    ros_args(params, {"image": IMAGE, "camera_info": INFO}, ns),
                    tmp_path / f"stop{i}.log", env, cwd=REPO)
                proc.wait_ready(READY_TEXT, 60)
                time.sleep(1.0)  # frames flowing through the model
                sig = signal.SIGINT if i % 2 == 0 else signal.SIGTERM
                t0 = time.monotonic()
                proc.proc.send_signal(sig)
                try:
                    code = proc.proc.wait(10)
                finally:
                    proc.stop()
                times.append(time.monotonic() - t0)
                assert code == 0, (sig, proc.output[-2000:])
                assert "Traceback" not in proc.output, proc.output[-2000:]
    finally:
        client.close()
    assert max(times) < 2.0, times
