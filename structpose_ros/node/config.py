"""Parameters of the ``relocalize`` node: their specs, validation and the NodeConfig (no rclpy).

Each parameter is written once, as a field of :class:`NodeConfig` (:func:`param`: default,
check of type and range, description, read-only flag); :data:`PARAMETERS` (what the node
declares), ``--help`` and ``config/relocalize.yaml`` derive from those fields. The gate's
and the automatic initial pose's defaults are those of their rules
(:class:`~structpose_ros.core.gate.GateConfig`,
:class:`~structpose_ros.node.initial_pose.AutoInitialPose`). Every check
raises :class:`ConfigError` with the parameter's name and the offending value.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, field, fields, replace
from typing import Any

import numpy as np

from structpose_ros.core.camera import CameraModel
from structpose_ros.core.covariance import CovarianceScale
from structpose_ros.core.gate import GATE_MODES, GateConfig
from structpose_ros.core.publish import DEFAULT_MIN_QUALITY
from structpose_ros.core.robot_frames import RobotFrames, transform_from_list
from structpose_ros.model.config import PRECISIONS, SOLVERS
from structpose_ros.node.initial_pose import AutoInitialPose
from structpose_ros.pipeline.config import ProcessorConfig, is_map_set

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


def _number(name: str, raw: Any) -> float:
    if isinstance(raw, bool) or not isinstance(raw, (int, float, np.floating, np.integer)):
        raise ConfigError(f"parameter {name} must be a number, got {raw!r}")
    value = float(raw)
    if not math.isfinite(value):
        raise ConfigError(f"parameter {name} must be finite, got {value!r}")
    return value


def _positive(name: str, raw: Any) -> float:
    value = _number(name, raw)
    if value <= 0:
        raise ConfigError(f"parameter {name} must be > 0, got {value!r}")
    return value


def _string(name: str, raw: Any) -> str:
    if not isinstance(raw, str):
        raise ConfigError(f"parameter {name} must be a string, got {raw!r}")
    return raw


def _flag(name: str, raw: Any) -> bool:
    if not isinstance(raw, bool):
        raise ConfigError(f"parameter {name} must be true or false, got {raw!r}")
    return raw


def _device(name: str, raw: Any) -> str:
    value = _string(name, raw).strip().lower()
    ok = value in ("auto", "cpu", "cuda") or (value.startswith("cuda:") and value[5:].isdigit())
    if not ok:
        raise ConfigError(f"parameter {name} must be {DEVICE_HELP}, got {value!r}")
    return value


def _frame(name: str, raw: Any) -> str:
    value = _string(name, raw)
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


def _solver(name: str, raw: Any) -> str:
    value = _string(name, raw)
    if value not in ("", *SOLVERS):
        raise ConfigError(f"parameter {name} must be '' (the checkpoint's) or one of "
                          f"{list(SOLVERS)}, got {value!r}")
    return value


def _unit(name: str, raw: Any) -> float:
    value = _number(name, raw)
    if not 0.0 <= value <= 1.0:
        raise ConfigError(f"parameter {name} must lie in [0, 1], got {value!r}")
    return value


def _non_negative(name: str, raw: Any) -> float:
    value = _number(name, raw)
    if value < 0:
        raise ConfigError(f"parameter {name} must be >= 0, got {value!r}")
    return value


def _count(name: str, value: Any) -> int:
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < 1:
        raise ConfigError(f"parameter {name} must be an integer >= 1, got {value!r}")
    return int(value)


def _topic(name: str, raw: Any) -> str:
    value = _string(name, raw)
    if not value or any(c.isspace() for c in value):
        raise ConfigError(f"parameter {name} must be a topic name, got {value!r}")
    return value


def _transform_required(name: str, value: Any) -> tuple[float, ...]:
    return _transform(name, value, allow_empty=False)


def _transform_optional(name: str, value: Any) -> tuple[float, ...]:
    return _transform(name, value, allow_empty=True)


def _choice(choices: Any) -> Any:
    def check(name: str, raw: Any) -> str:
        value = _string(name, raw)
        if value not in choices:
            raise ConfigError(f"parameter {name} must be one of {list(choices)}, got "
                              f"{value!r}")
        return value
    return check


#: A parameter's check: (name, value) -> the normalised value, or ConfigError.
Check = Callable[[str, Any], Any]


def param(default: Any, check: Check, description: str, read_only: bool = False) -> Any:
    """A :class:`NodeConfig` field that is a node parameter: its one definition.

    ``check`` validates a value (its type and range); ``read_only`` parameters are fixed when
    the node starts. :data:`PARAMETERS`, ``--help`` and ``config/relocalize.yaml`` derive
    from these fields.
    """
    return field(default=default, metadata={"check": check, "description": description,
                                            "read_only": read_only})


@dataclass(frozen=True)
class NodeConfig:
    """The node's parameters, validated; each field is one parameter, defined once here."""

    model_path: str = param("", _string,
        "Checkpoint file written by 'structpose train' (required), or a map set file (.yaml: "
        "several checkpoints, each frame posed by the map whose quality is highest; README, "
        "'Map sets').", read_only=True)
    map_hint: str = param("", _string,
        "With a map set: the maps that may answer, comma-separated names (the floor the robot "
        "knows it is on); '' = all.")
    device: str = param("auto", _device,
        f"Where the model runs: {DEVICE_HELP}.", read_only=True)
    precision: str = param("auto", _choice(PRECISIONS),
        "The network's arithmetic: "
        + "; ".join(f"{k} = {v}" for k, v in PRECISIONS.items())
        + ". The pose solver always runs in float64; the choice is logged and on "
        "/diagnostics.", read_only=True)
    map_frame: str = param("map", _frame,
        "frame_id of ~/pose and ~/pose_with_covariance: the "
        "robot's z-up map frame.")
    scene_to_map: tuple[float, ...] = param((0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 1.0),
                                            _transform_required,
        "Pose of the model's scene frame in the map frame, [x, y, z, qx, qy, qz, qw] "
        "(metres, unit quaternion): X_map = scene_to_map * X_scene.")
    camera_to_base: tuple[float, ...] = param((), _transform_optional,
        "Pose of the camera optical frame in the robot's base "
        "frame, [x, y, z, qx, qy, qz, qw]; ~/pose_with_covariance then carries the base "
        "pose. Empty: it carries the camera's pose.")
    qos: str = param("sensor_data", _choice(QOS_CHOICES),
        "QoS of the image and camera_info subscriptions: "
        + "; ".join(f"{k} = {v}" for k, v in QOS_CHOICES.items()) + ".", read_only=True)
    image_transport: str = param("raw", _choice(TRANSPORT_CHOICES),
        "How images arrive: "
        + "; ".join(f"{k} = {v}" for k, v in TRANSPORT_CHOICES.items()) + ".", read_only=True)
    solver: str = param("", _solver,
        "Pose solver: '' = the checkpoint's (chosen on validation frames "
        "when it was trained; robust for checkpoints that store none); kabsch = one "
        "weighted Kabsch alignment (the paper); robust = Kabsch then Cauchy re-weighted "
        "steps (structpose_ros.model.solver). The covariance factors are the checkpoint's "
        "for that solver.", read_only=True)
    min_quality: float = param(DEFAULT_MIN_QUALITY, _unit,
        "Frames whose quality lies below this "
        "publish no pose; they are counted as low_quality. Quality is the checkpoint's "
        "calibrated confidence where it has one (the probability that the pose lies "
        "within 10 cm / 10 deg of the truth), else the figure mean weight x "
        "exp(-weighted RMS residual / 0.1 m); both in [0, 1].")
    position_covariance_scale: float = param(0.0, _non_negative,
        "Calibration factor k_pos of the position "
        "block of the published covariance, k_pos * S (see "
        "structpose_ros.core.covariance). 0: the checkpoint's fitted value "
        "(extra.covariance_scale, written by 'structpose calibrate'), else the built-in "
        "default.")
    rotation_covariance_scale: float = param(0.0, _non_negative,
        "Calibration factor k_rot of the rotation "
        "block, k_rot * C_rot; 0: the checkpoint's, else the built-in default.")
    intrinsics_tolerance: float = param(0.05, _positive,
        "Largest relative difference between the live "
        "camera (K scaled to the network input, and the aspect ratio) and the "
        "checkpoint's training camera before a throttled warning: |dfx|/fx, |dfy|/fy, "
        "|dcx|/width, |dcy|/height, |d aspect|/aspect.")
    rectify: bool = param(False, _flag,
        "Undistort images whose CameraInfo has non-zero distortion "
        "(plumb_bob, rational_polynomial, equidistant) before the model, keeping K. "
        "False: such frames are refused.")
    debug_images: bool = param(False, _flag,
        "Build and publish ~/debug/* even when nobody "
        "subscribes (they are otherwise built only for subscribers).")
    debug_raw: bool = param(False, _flag,
        "Also publish the raw maps as 32FC1 on "
        "~/debug/depth_raw, ~/debug/weights_raw, ~/debug/endpoint_error_raw.")
    debug_max_depth: float = param(6.0, _positive,
        "Depth (metres) drawn at full brightness in "
        "~/debug/depth.")
    diagnostics_period: float = param(1.0, _positive,
        "Seconds between /diagnostics messages.", read_only=True)
    diagnostics_no_pose_s: float = param(10.0, _positive,
        "/diagnostics says WARN when frames arrive but "
        "no pose was published for this long (seconds), with the refusal reasons and "
        "the quality seen.")
    diagnostics_no_frames_s: float = param(5.0, _positive,
        "/diagnostics says ERROR when no image arrived "
        "for this long (seconds; from the start, too).")
    log_throttle: float = param(5.0, _non_negative,
        "Seconds between two warnings for the same reason.")
    camera_info_wait_s: float = param(0.5, _non_negative,
        "An image that arrives before any CameraInfo of its "
        "frame_id waits this long (seconds) for one, then is refused as no_camera_info.")
    camera_info_cache_size: int = param(16, _count,
        "CameraInfo messages kept, one per frame_id, the "
        "least recently used evicted first (counted as camera_info_evicted).", read_only=True)
    depth: bool = param(False, _flag,
        "Also subscribe to depth (remap it), a depth image registered to "
        "the colour camera (same frame_id and field of view); measured depth replaces "
        "the predicted one where valid. A frame without a depth within "
        "depth_tolerance_s is posed from RGB alone (both counted).", read_only=True)
    depth_transport: str = param("raw", _choice(DEPTH_TRANSPORT_CHOICES),
        "How depth arrives: "
        + "; ".join(f"{k} = {v}" for k, v in DEPTH_TRANSPORT_CHOICES.items()) + ".", read_only=True)
    depth_tolerance_s: float = param(0.02, _non_negative,
        "Largest stamp difference (seconds) between an "
        "image and the depth paired with it.")
    initial_pose_topic: str = param("/initialpose", _topic,
        "Topic of the initial pose "
        "(geometry_msgs/PoseWithCovarianceStamped, base frame in map_frame) published "
        "on a ~/trigger_initial_pose call or by the automatic mode.", read_only=True)
    initial_pose_timeout_s: float = param(5.0, _positive,
        "A ~/trigger_initial_pose call fails (with the "
        "reason) when no frame passes min_quality within this many seconds.")
    initial_pose_auto: bool = param(False, _flag,
        "Automatic mode: also publish an initial pose by "
        "itself, at most once per initial_pose_period_s, only above "
        "initial_pose_min_quality, only past the consistency gate, and only when it "
        "disagrees with the robot's estimate on robot_pose_topic.")
    initial_pose_period_s: float = param(AutoInitialPose.period_s, _non_negative,
        "Automatic mode: seconds between two initial "
        "poses at least.")
    initial_pose_min_quality: float = param(AutoInitialPose.min_quality, _unit,
        "Automatic mode: the quality a pose needs.")
    initial_pose_disagreement_m: float = param(AutoInitialPose.disagreement_m, _positive,
        "Automatic mode: publish only when the pose "
        "is farther than this (metres) from the robot's estimate...")
    initial_pose_disagreement_deg: float = param(AutoInitialPose.disagreement_deg, _positive,
        "...or turned more than this (degrees).")
    robot_pose_topic: str = param("/amcl_pose", _topic,
        "The robot's own estimate of its base pose "
        "in map_frame (geometry_msgs/PoseWithCovarianceStamped; AMCL's /amcl_pose), "
        "read by the automatic mode; one older than 10 s counts as none, and so does one "
        "in another frame than the pose's (a map set's other map; an empty frame_id is "
        "map_frame).", read_only=True)
    gate: str = param(GateConfig.mode, _choice(GATE_MODES),
        "Consistency gate on ~/pose and ~/pose_with_covariance: "
        + "; ".join(f"{k} = {v}" for k, v in GATE_MODES.items())
        + " (odom subscribes to odom, nav_msgs/Odometry). Refusals count as "
        "rejected_inconsistent.", read_only=True)
    gate_position_m: float = param(GateConfig.position_m, _positive,
        "Gate: largest position disagreement (metres).", read_only=True)
    gate_rotation_deg: float = param(GateConfig.rotation_deg, _positive,
        "Gate: largest rotation disagreement (degrees).", read_only=True)
    gate_consecutive: int = param(GateConfig.consecutive, _count,
        "Gate: poses that must agree with each other (the "
        "consecutive mode, and the odom mode without an anchor or to replace one).", read_only=True)
    gate_drift: float = param(GateConfig.drift, _non_negative,
        "Gate, odom mode: position allowance per metre travelled "
        "since the anchor (odometry drift).", read_only=True)
    odom_tolerance_s: float = param(0.1, _non_negative,
        "Gate, odom mode: largest stamp difference (seconds) "
        "between an image and the odometry message used for it.")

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

    def auto_initial_pose(self) -> AutoInitialPose:
        """The automatic initial pose's rule."""
        return AutoInitialPose(self.initial_pose_period_s, self.initial_pose_min_quality,
                               self.initial_pose_disagreement_m,
                               self.initial_pose_disagreement_deg)

    def processor_config(self, covariance_scale: CovarianceScale,
                         camera: CameraModel | None) -> ProcessorConfig:
        """The frame processor's settings (``camera``: the checkpoint's training camera)."""
        return ProcessorConfig(self.frames(), covariance_scale, self.min_quality, self.rectify,
                               camera, self.intrinsics_tolerance, self.gate_config())

    def require_map_options(self) -> None:
        """ConfigError for a map_hint without a map set, or a scene_to_map with one.

        With a map set, each map's scene_to_map is in the map set file.
        """
        if not is_map_set(self.model_path):
            if self.map_hint:
                raise ConfigError(f"parameter map_hint {self.map_hint!r} needs a map set in "
                                  f"model_path, got the checkpoint {self.model_path}")
        elif not np.allclose(transform_from_list(self.scene_to_map), np.eye(4)):
            raise ConfigError("parameter scene_to_map must stay the identity with a map set "
                              f"({self.model_path}): each map's scene_to_map is in the file")

    def require_model(self) -> None:
        """ConfigError unless ``model_path`` is set."""
        if not self.model_path:
            raise ConfigError("parameter model_path is required: pass -p model_path:=CKPT.pt "
                              "(a checkpoint written by 'structpose train')")


@dataclass(frozen=True)
class ParamSpec:
    """One node parameter as the node declares it (derived from a :class:`NodeConfig` field)."""

    name: str
    default: Any  # as ROS takes it: lists for tuples
    description: str
    read_only: bool
    check: Check


PARAMETERS: tuple[ParamSpec, ...] = tuple(
    ParamSpec(f.name, list(f.default) if isinstance(f.default, tuple) else f.default,
              f.metadata["description"], f.metadata["read_only"], f.metadata["check"])
    for f in fields(NodeConfig))
SPECS = {p.name: p for p in PARAMETERS}


def check_parameter(name: str, value: Any) -> Any:
    """The validated (normalised) value of parameter ``name``, or :class:`ConfigError`."""
    if name not in SPECS:
        raise ConfigError(f"unknown parameter {name!r}; known: {sorted(SPECS)}")
    return SPECS[name].check(name, value)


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
