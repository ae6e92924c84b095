"""Parameters of the ``relocalize`` node: their specs, validation and the NodeConfig (no rclpy).

:data:`PARAMETERS` is the single list the node declares (with these descriptions),
``config/relocalize.yaml`` documents and the tests check against each other. Every check
raises :class:`ConfigError` with the parameter's name and the offending value.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace
from typing import Any

import numpy as np

from structpose_ros.core.gate import GATE_MODES, GateConfig
from structpose_ros.core.publish import DEFAULT_MIN_QUALITY
from structpose_ros.core.robot_frames import RobotFrames, transform_from_list
from structpose_ros.model.config import PRECISIONS, SOLVERS

#: QoS choices of the input subscriptions: name -> what it means.
QOS_CHOICES = {
    "sensor_data": "best effort, keep last 5 (rclpy qos_profile_sensor_data; what most "
                   "camera drivers offer)",
    "reliable": "reliable, keep last 10 (what rosbag2's player and structpose play offer)",
}
#: image_transport choices of the image subscription: name -> what it subscribes.
TRANSPORT_CHOICES = {
    "raw": "sensor_msgs/Image on image",
    "compressed": "sensor_msgs/CompressedImage (jpeg or png) on <image>/compressed, the name "
                  "image_transport gives it (remap image, not image/compressed)",
}
#: Transports of the depth subscription: name -> what it subscribes.
DEPTH_TRANSPORT_CHOICES = {
    "raw": "sensor_msgs/Image (16UC1 millimetres or 32FC1 metres) on depth",
    "compressedDepth": "sensor_msgs/CompressedImage (compressed_depth_image_transport, PNG) on "
                       "<depth>/compressedDepth",
}
DEVICE_HELP = "auto (CUDA if available, else CPU) | cpu | cuda | cuda:N"


class ConfigError(ValueError):
    """A parameter value the node refuses; the message names the parameter and the value."""


@dataclass(frozen=True)
class ParamSpec:
    """One node parameter: name, default, description; ``read_only`` ones are fixed at start."""

    name: str
    default: Any
    description: str
    read_only: bool = False


PARAMETERS: tuple[ParamSpec, ...] = (
    ParamSpec("model_path", "", "Checkpoint file written by 'structpose train' (required).",
              read_only=True),
    ParamSpec("device", "auto", f"Where the model runs: {DEVICE_HELP}.", read_only=True),
    ParamSpec("precision", "auto", "The network's arithmetic: "
              + "; ".join(f"{k} = {v}" for k, v in PRECISIONS.items())
              + ". The pose solver always runs in float64; the choice is logged and on "
              "/diagnostics.", read_only=True),
    ParamSpec("map_frame", "map", "frame_id of ~/pose and ~/pose_with_covariance: the "
              "robot's z-up map frame."),
    ParamSpec("scene_to_map", [0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 1.0],
              "Pose of the model's scene frame in the map frame, [x, y, z, qx, qy, qz, qw] "
              "(metres, unit quaternion): X_map = scene_to_map * X_scene."),
    ParamSpec("camera_to_base", [], "Pose of the camera optical frame in the robot's base "
              "frame, [x, y, z, qx, qy, qz, qw]; ~/pose_with_covariance then carries the base "
              "pose. Empty: it carries the camera's pose."),
    ParamSpec("qos", "sensor_data", "QoS of the image and camera_info subscriptions: "
              + "; ".join(f"{k} = {v}" for k, v in QOS_CHOICES.items()) + ".", read_only=True),
    ParamSpec("image_transport", "raw", "How images arrive: "
              + "; ".join(f"{k} = {v}" for k, v in TRANSPORT_CHOICES.items()) + ".",
              read_only=True),
    ParamSpec("solver", "", "Pose solver: '' = the checkpoint's (chosen on validation frames "
              "when it was trained; kabsch for checkpoints that store none); kabsch = one "
              "weighted Kabsch alignment (the paper); robust = Kabsch then Cauchy re-weighted "
              "steps (structpose_ros.model.solver). The covariance factors are the checkpoint's "
              "for that solver.", read_only=True),
    ParamSpec("min_quality", DEFAULT_MIN_QUALITY, "Frames whose quality lies below this "
              "publish no pose; they are counted as low_quality. Quality is the checkpoint's "
              "calibrated confidence where it has one (the probability that the pose lies "
              "within 10 cm / 10 deg of the truth), else the figure mean weight x "
              "exp(-weighted RMS residual / 0.1 m); both in [0, 1]."),
    ParamSpec("position_covariance_scale", 0.0, "Calibration factor k_pos of the position "
              "block of the published covariance, k_pos * S (see "
              "structpose_ros.core.covariance). 0: the checkpoint's fitted value "
              "(extra.covariance_scale, written by 'structpose calibrate'), else the built-in "
              "default."),
    ParamSpec("rotation_covariance_scale", 0.0, "Calibration factor k_rot of the rotation "
              "block, k_rot * C_rot; 0: the checkpoint's, else the built-in default."),
    ParamSpec("intrinsics_tolerance", 0.05, "Largest relative difference between the live "
              "camera (K scaled to the network input, and the aspect ratio) and the "
              "checkpoint's training camera before a throttled warning: |dfx|/fx, |dfy|/fy, "
              "|dcx|/width, |dcy|/height, |d aspect|/aspect."),
    ParamSpec("rectify", False, "Undistort images whose CameraInfo has non-zero distortion "
              "(plumb_bob, rational_polynomial, equidistant) before the model, keeping K. "
              "False: such frames are refused."),
    ParamSpec("debug_images", False, "Build and publish ~/debug/* even when nobody "
              "subscribes (they are otherwise built only for subscribers)."),
    ParamSpec("debug_raw", False, "Also publish the raw maps as 32FC1 on "
              "~/debug/depth_raw, ~/debug/weights_raw, ~/debug/endpoint_error_raw."),
    ParamSpec("debug_max_depth", 6.0, "Depth (metres) drawn at full brightness in "
              "~/debug/depth."),
    ParamSpec("diagnostics_period", 1.0, "Seconds between /diagnostics messages.",
              read_only=True),
    ParamSpec("diagnostics_no_pose_s", 10.0, "/diagnostics says WARN when frames arrive but "
              "no pose was published for this long (seconds), with the refusal reasons and "
              "the quality seen."),
    ParamSpec("diagnostics_no_frames_s", 5.0, "/diagnostics says ERROR when no image arrived "
              "for this long (seconds; from the start, too)."),
    ParamSpec("log_throttle", 5.0, "Seconds between two warnings for the same reason."),
    ParamSpec("camera_info_wait_s", 0.5, "An image that arrives before any CameraInfo of its "
              "frame_id waits this long (seconds) for one, then is refused as no_camera_info."),
    ParamSpec("camera_info_cache_size", 16, "CameraInfo messages kept, one per frame_id, the "
              "least recently used evicted first (counted as camera_info_evicted).",
              read_only=True),
    ParamSpec("depth", False, "Also subscribe to depth (remap it), a depth image registered to "
              "the colour camera (same frame_id and field of view); measured depth replaces "
              "the predicted one where valid. A frame without a depth within "
              "depth_tolerance_s is posed from RGB alone (both counted).", read_only=True),
    ParamSpec("depth_transport", "raw", "How depth arrives: "
              + "; ".join(f"{k} = {v}" for k, v in DEPTH_TRANSPORT_CHOICES.items()) + ".",
              read_only=True),
    ParamSpec("depth_tolerance_s", 0.02, "Largest stamp difference (seconds) between an "
              "image and the depth paired with it."),
    ParamSpec("initial_pose_topic", "/initialpose", "Topic of the initial pose "
              "(geometry_msgs/PoseWithCovarianceStamped, base frame in map_frame) published "
              "on a ~/trigger_initial_pose call or by the automatic mode.", read_only=True),
    ParamSpec("initial_pose_timeout_s", 5.0, "A ~/trigger_initial_pose call fails (with the "
              "reason) when no frame passes min_quality within this many seconds."),
    ParamSpec("initial_pose_auto", False, "Automatic mode: also publish an initial pose by "
              "itself, at most once per initial_pose_period_s, only above "
              "initial_pose_min_quality, only past the consistency gate, and only when it "
              "disagrees with the robot's estimate on robot_pose_topic."),
    ParamSpec("initial_pose_period_s", 30.0, "Automatic mode: seconds between two initial "
              "poses at least."),
    ParamSpec("initial_pose_min_quality", 0.3, "Automatic mode: the quality a pose needs."),
    ParamSpec("initial_pose_disagreement_m", 0.5, "Automatic mode: publish only when the pose "
              "is farther than this (metres) from the robot's estimate..."),
    ParamSpec("initial_pose_disagreement_deg", 15.0, "...or turned more than this (degrees)."),
    ParamSpec("robot_pose_topic", "/amcl_pose", "The robot's own estimate of its base pose "
              "in map_frame (geometry_msgs/PoseWithCovarianceStamped; AMCL's /amcl_pose), "
              "read by the automatic mode; one older than 10 s counts as none.",
              read_only=True),
    ParamSpec("gate", "off", "Consistency gate on ~/pose and ~/pose_with_covariance: "
              + "; ".join(f"{k} = {v}" for k, v in GATE_MODES.items())
              + " (odom subscribes to odom, nav_msgs/Odometry). Refusals count as "
              "rejected_inconsistent.", read_only=True),
    ParamSpec("gate_position_m", 0.5, "Gate: largest position disagreement (metres).",
              read_only=True),
    ParamSpec("gate_rotation_deg", 15.0, "Gate: largest rotation disagreement (degrees).",
              read_only=True),
    ParamSpec("gate_consecutive", 3, "Gate: poses that must agree with each other (the "
              "consecutive mode, and the odom mode without an anchor or to replace one).",
              read_only=True),
    ParamSpec("gate_drift", 0.1, "Gate, odom mode: position allowance per metre travelled "
              "since the anchor (odometry drift).", read_only=True),
    ParamSpec("odom_tolerance_s", 0.1, "Gate, odom mode: largest stamp difference (seconds) "
              "between an image and the odometry message used for it."),
)
SPECS = {p.name: p for p in PARAMETERS}


@dataclass(frozen=True)
class NodeConfig:
    """Validated node parameters (see :data:`PARAMETERS` for their meaning)."""

    model_path: str = ""
    device: str = "auto"
    precision: str = "auto"
    map_frame: str = "map"
    scene_to_map: tuple[float, ...] = (0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 1.0)
    camera_to_base: tuple[float, ...] = ()
    qos: str = "sensor_data"
    image_transport: str = "raw"
    solver: str = ""
    min_quality: float = DEFAULT_MIN_QUALITY
    position_covariance_scale: float = 0.0
    rotation_covariance_scale: float = 0.0
    intrinsics_tolerance: float = 0.05
    rectify: bool = False
    debug_images: bool = False
    debug_raw: bool = False
    debug_max_depth: float = 6.0
    diagnostics_period: float = 1.0
    diagnostics_no_pose_s: float = 10.0
    diagnostics_no_frames_s: float = 5.0
    log_throttle: float = 5.0
    camera_info_wait_s: float = 0.5
    camera_info_cache_size: int = 16
    depth: bool = False
    depth_transport: str = "raw"
    depth_tolerance_s: float = 0.02
    initial_pose_topic: str = "/initialpose"
    initial_pose_timeout_s: float = 5.0
    initial_pose_auto: bool = False
    initial_pose_period_s: float = 30.0
    initial_pose_min_quality: float = 0.3
    initial_pose_disagreement_m: float = 0.5
    initial_pose_disagreement_deg: float = 15.0
    robot_pose_topic: str = "/amcl_pose"
    gate: str = "off"
    gate_position_m: float = 0.5
    gate_rotation_deg: float = 15.0
    gate_consecutive: int = 3
    gate_drift: float = 0.1
    odom_tolerance_s: float = 0.1

    @classmethod
    def from_parameters(cls, values: dict[str, Any]) -> "NodeConfig":
        """Config from a name -> value mapping (missing names keep their defaults)."""
        unknown = sorted(set(values) - set(SPECS))
        if unknown:
            raise ConfigError(f"unknown parameter(s) {unknown}; known: {sorted(SPECS)}")
        return cls().updated(values)

    def updated(self, values: dict[str, Any]) -> "NodeConfig":
        """A copy with ``values`` applied, each checked by :func:`check_parameter`."""
        return replace(self, **{k: check_parameter(k, v) for k, v in values.items()})

    def frames(self) -> RobotFrames:
        """The configured scene -> map and camera -> base transforms."""
        return RobotFrames(transform_from_list(self.scene_to_map, "scene_to_map"),
                           transform_from_list(self.camera_to_base, "camera_to_base")
                           if self.camera_to_base else None)

    def gate_config(self) -> GateConfig:
        """The consistency gate's settings."""
        return GateConfig(self.gate, self.gate_position_m, self.gate_rotation_deg,
                          self.gate_consecutive, self.gate_drift)

    def require_model(self) -> None:
        """ConfigError unless ``model_path`` is set."""
        if not self.model_path:
            raise ConfigError("parameter model_path is required: pass -p model_path:=CKPT.pt "
                              "(a checkpoint written by 'structpose train')")


def _number(name: str, value: Any) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float, np.floating, np.integer)):
        raise ConfigError(f"parameter {name} must be a number, got {value!r}")
    value = float(value)
    if not math.isfinite(value):
        raise ConfigError(f"parameter {name} must be finite, got {value!r}")
    return value


def _positive(name: str, value: Any) -> float:
    value = _number(name, value)
    if value <= 0:
        raise ConfigError(f"parameter {name} must be > 0, got {value!r}")
    return value


def _string(name: str, value: Any) -> str:
    if not isinstance(value, str):
        raise ConfigError(f"parameter {name} must be a string, got {value!r}")
    return value


def _flag(name: str, value: Any) -> bool:
    if not isinstance(value, bool):
        raise ConfigError(f"parameter {name} must be true or false, got {value!r}")
    return value


def _device(name: str, value: Any) -> str:
    value = _string(name, value).strip().lower()
    ok = value in ("auto", "cpu", "cuda") or (value.startswith("cuda:") and value[5:].isdigit())
    if not ok:
        raise ConfigError(f"parameter {name} must be {DEVICE_HELP}, got {value!r}")
    return value


def _frame(name: str, value: Any) -> str:
    value = _string(name, value)
    if not value or value.startswith("/") or any(c.isspace() for c in value):
        raise ConfigError(f"parameter {name} must be a non-empty frame id without a leading "
                          f"'/' or spaces (REP 105), got {value!r}")
    return value


def _transform(name: str, value: Any, allow_empty: bool) -> tuple[float, ...]:
    if value is None and allow_empty:  # an empty YAML list reaches rclpy as "not set"
        return ()
    if isinstance(value, (str, bytes)) or not hasattr(value, "__len__"):
        raise ConfigError(f"parameter {name} must be a list [x, y, z, qx, qy, qz, qw], "
                          f"got {value!r}")
    values = list(value)
    if not values and allow_empty:
        return ()
    if any(isinstance(v, bool) for v in values):
        raise ConfigError(f"parameter {name} must hold numbers, got {values!r}")
    try:
        transform_from_list(values, f"parameter {name}")
    except ValueError as err:
        raise ConfigError(str(err)) from None
    return tuple(float(v) for v in values)


def _solver(name: str, value: Any) -> str:
    value = _string(name, value)
    if value not in ("", *SOLVERS):
        raise ConfigError(f"parameter {name} must be '' (the checkpoint's) or one of "
                          f"{list(SOLVERS)}, got {value!r}")
    return value


def _unit(name: str, value: Any) -> float:
    value = _number(name, value)
    if not 0.0 <= value <= 1.0:
        raise ConfigError(f"parameter {name} must lie in [0, 1], got {value!r}")
    return value


def _non_negative(name: str, value: Any) -> float:
    value = _number(name, value)
    if value < 0:
        raise ConfigError(f"parameter {name} must be >= 0, got {value!r}")
    return value


def _count(name: str, value: Any) -> int:
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < 1:
        raise ConfigError(f"parameter {name} must be an integer >= 1, got {value!r}")
    return int(value)


def _topic(name: str, value: Any) -> str:
    value = _string(name, value)
    if not value or any(c.isspace() for c in value):
        raise ConfigError(f"parameter {name} must be a topic name, got {value!r}")
    return value


def _choice(choices: Any) -> Any:
    def check(name: str, value: Any) -> str:
        value = _string(name, value)
        if value not in choices:
            raise ConfigError(f"parameter {name} must be one of {list(choices)}, got "
                              f"{value!r}")
        return value
    return check


_CHECKS = {
    "model_path": _string,
    "device": _device,
    "precision": _choice(PRECISIONS),
    "map_frame": _frame,
    "scene_to_map": lambda n, v: _transform(n, v, allow_empty=False),
    "camera_to_base": lambda n, v: _transform(n, v, allow_empty=True),
    "qos": _choice(QOS_CHOICES),
    "image_transport": _choice(TRANSPORT_CHOICES),
    "solver": _solver,
    "min_quality": _unit,
    "position_covariance_scale": _non_negative,
    "rotation_covariance_scale": _non_negative,
    "intrinsics_tolerance": _positive,
    "rectify": _flag,
    "debug_images": _flag,
    "debug_raw": _flag,
    "debug_max_depth": _positive,
    "diagnostics_period": _positive,
    "diagnostics_no_pose_s": _positive,
    "diagnostics_no_frames_s": _positive,
    "log_throttle": _non_negative,
    "camera_info_wait_s": _non_negative,
    "camera_info_cache_size": _count,
    "depth": _flag,
    "depth_transport": _choice(DEPTH_TRANSPORT_CHOICES),
    "depth_tolerance_s": _non_negative,
    "initial_pose_topic": _topic,
    "initial_pose_timeout_s": _positive,
    "initial_pose_auto": _flag,
    "initial_pose_period_s": _non_negative,
    "initial_pose_min_quality": _unit,
    "initial_pose_disagreement_m": _positive,
    "initial_pose_disagreement_deg": _positive,
    "robot_pose_topic": _topic,
    "gate": _choice(GATE_MODES),
    "gate_position_m": _positive,
    "gate_rotation_deg": _positive,
    "gate_consecutive": _count,
    "gate_drift": _non_negative,
    "odom_tolerance_s": _non_negative,
}
assert set(_CHECKS) == set(SPECS), "every parameter needs a check"


def check_parameter(name: str, value: Any) -> Any:
    """The validated (normalised) value of parameter ``name``, or :class:`ConfigError`."""
    if name not in _CHECKS:
        raise ConfigError(f"unknown parameter {name!r}; known: {sorted(SPECS)}")
    return _CHECKS[name](name, value)


def _edit_distance(a: str, b: str) -> int:
    """Levenshtein distance between two names."""
    prev = list(range(len(b) + 1))
    for i, ca in enumerate(a, 1):
        cur = [i]
        for j, cb in enumerate(b, 1):
            cur.append(min(prev[j] + 1, cur[j - 1] + 1, prev[j - 1] + (ca != cb)))
        prev = cur
    return prev[-1]


def unknown_parameters(names: Any) -> tuple[list[str], list[str]]:
    """(errors, warnings) for parameter names the node does not know.

    A name within edit distance 2 of a known one is a typo (an error naming the known one);
    other unknown names are warned about (a shared ``/**`` params file carries other nodes'
    keys). ROS's own ``use_sim_time`` etc. are not unknown.
    """
    errors, warnings = [], []
    for name in sorted(n for n in set(names) - set(SPECS)
                       if n.split(".")[0] not in ROS_PARAMETERS):
        close = sorted(SPECS, key=lambda k: _edit_distance(name, k))[0]
        if _edit_distance(name, close) <= 2:
            errors.append(f"unknown parameter {name!r}: did you mean {close!r}?")
        else:
            warnings.append(f"parameter {name!r} is not one of this node's (ignored)")
    return errors, warnings


#: Parameters rclpy itself may declare or pass to every node.
ROS_PARAMETERS = ("use_sim_time", "start_type_description_service", "qos_overrides")


def help_text(executable: str = "relocalize") -> str:
    """``--help``: usage and every parameter with its default and description."""
    import textwrap

    lines = [f"usage: {executable} [--ros-args -p NAME:=VALUE ... | --params-file FILE]",
             "", "Camera pose in the map from one RGB image (structpose_ros). Parameters "
             "(read-only ones are fixed at start):", ""]
    for spec in PARAMETERS:
        ro = ", read-only" if spec.read_only else ""
        lines.append(f"  {spec.name} (default {spec.default!r}{ro})")
        lines += textwrap.wrap(spec.description, 88, initial_indent="      ",
                               subsequent_indent="      ", break_on_hyphens=False)
    lines += ["", "Example: relocalize --ros-args -p model_path:=model.pt -r image:=/camera/"
              "color/image_raw -r camera_info:=/camera/color/camera_info"]
    return "\n".join(lines)


def parameters_yaml(node_name: str = "relocalize") -> str:
    """The text of ``config/relocalize.yaml``: every parameter, its default and description.

    Load it with ``--ros-args --params-file config/relocalize.yaml``; ``model_path`` must
    still be set (there or with ``-p model_path:=...``).
    """
    import textwrap

    import yaml

    lines = [
        "# Parameters of the structpose_ros 'relocalize' node, with their defaults.",
        "# Generated from structpose_ros/node/config.py (PARAMETERS); a test keeps them equal.",
        "# Use: relocalize --ros-args --params-file config/relocalize.yaml "
        "-p model_path:=model.pt",
        "# Parameters marked (read-only) are fixed when the node starts; the others can be",
        "# changed at run time (ros2 param set), and a bad value is refused by name.",
        f"/**/{node_name}:  # this node's name in any namespace",
        "  ros__parameters:",
    ]
    for spec in PARAMETERS:
        text = spec.description + (" (read-only)" if spec.read_only else "")
        for line in textwrap.wrap(text, 90, break_on_hyphens=False):
            lines.append(f"    # {line}")
        value = yaml.safe_dump({spec.name: spec.default}, default_flow_style=True,
                               width=1000).strip()
        lines.append(f"    {value[1:-1]}")
    return "\n".join(lines) + "\n"
