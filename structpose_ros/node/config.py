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

from structpose_ros.core.publish import DEFAULT_MIN_QUALITY
from structpose_ros.core.robot_frames import RobotFrames, transform_from_list
from structpose_ros.model.config import SOLVERS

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
    ParamSpec("min_quality", DEFAULT_MIN_QUALITY, "Frames whose quality (in [0, 1], "
              "mean weight x exp(-weighted RMS residual / 0.1 m)) lies below this publish no "
              "pose; they are counted as low_quality."),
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
    ParamSpec("log_throttle", 5.0, "Seconds between two warnings for the same reason."),
)
SPECS = {p.name: p for p in PARAMETERS}


@dataclass(frozen=True)
class NodeConfig:
    """Validated node parameters (see :data:`PARAMETERS` for their meaning)."""

    model_path: str = ""
    device: str = "auto"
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
    log_throttle: float = 5.0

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


def _qos(name: str, value: Any) -> str:
    value = _string(name, value)
    if value not in QOS_CHOICES:
        raise ConfigError(f"parameter {name} must be one of {list(QOS_CHOICES)}, got {value!r}")
    return value


def _solver(name: str, value: Any) -> str:
    value = _string(name, value)
    if value not in ("", *SOLVERS):
        raise ConfigError(f"parameter {name} must be '' (the checkpoint's) or one of "
                          f"{list(SOLVERS)}, got {value!r}")
    return value


def _transport(name: str, value: Any) -> str:
    value = _string(name, value)
    if value not in TRANSPORT_CHOICES:
        raise ConfigError(f"parameter {name} must be one of {list(TRANSPORT_CHOICES)}, got "
                          f"{value!r}")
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


_CHECKS = {
    "model_path": _string,
    "device": _device,
    "map_frame": _frame,
    "scene_to_map": lambda n, v: _transform(n, v, allow_empty=False),
    "camera_to_base": lambda n, v: _transform(n, v, allow_empty=True),
    "qos": _qos,
    "image_transport": _transport,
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
    "log_throttle": _non_negative,
}
assert set(_CHECKS) == set(SPECS), "every parameter needs a check"


def check_parameter(name: str, value: Any) -> Any:
    """The validated (normalised) value of parameter ``name``, or :class:`ConfigError`."""
    if name not in _CHECKS:
        raise ConfigError(f"unknown parameter {name!r}; known: {sorted(SPECS)}")
    return _CHECKS[name](name, value)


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
