"""ROS 2 Jazzy message definitions, assembled the way rosbag2 writes them into MCAP schemas.

rosbag2 (``rosbag2_cpp::LocalMessageDefinitionSource::get_full_text``) stores, as the data of
each MCAP ``ros2msg`` schema, the root type's ``.msg`` file followed by one block per
dependency, depth first, each dependency once, dependencies of a file in sorted order::

    <text of pkg/msg/Root.msg>
    ================================================================================
    MSG: std_msgs/Header
    <text of std_msgs/msg/Header.msg>
    ...

Dependencies are the first word of each non-comment line that is not a primitive type
(``Header`` inside package ``std_msgs`` means ``std_msgs/Header``). :func:`full_definition`
reproduces that algorithm over the ``.msg`` texts below, which are copied byte for byte from
the Jazzy packages' ``share/<pkg>/msg/<Type>.msg`` (sensor_msgs 5.3, geometry_msgs 5.3,
std_msgs, builtin_interfaces 2.0, nav_msgs, diagnostic_msgs, rosgraph_msgs); tf2_msgs'
one-line ``TFMessage.msg`` from ros2/geometry2. Keeping them here lets bags be written
without a ROS installation; a test rebuilds them from an installed ``share`` folder.
"""

from __future__ import annotations

import re
from functools import cache
from pathlib import Path

#: Separator line rosbag2 writes between definitions (80 '=' characters).
SEPARATOR = "=" * 80

_PRIMITIVES = frozenset({
    "bool", "byte", "char", "float32", "float64", "int8", "uint8", "int16", "uint16",
    "int32", "uint32", "int64", "uint64", "string"})
# rosbag2's MSG_FIELD_TYPE_REGEX: the type word at the start of a line, before any array suffix.
_FIELD_TYPE = re.compile(r"(?:^|\n)\s*([a-zA-Z0-9_/]+)(?:\[[^\]]*\])?\s+")

_MSG_FILES: dict[str, str] = {
    "builtin_interfaces/msg/Time": (
        "# This message communicates ROS Time defined here:\n"
        "# https://design.ros2.org/articles/clock_and_time.html\n"
        "\n"
        "# The seconds component, valid over all int32 values.\n"
        "int32 sec\n"
        "\n"
        "# The nanoseconds component, valid in the range [0, 1e9), to be added to "
        "the seconds component. \n"
        "# e.g.\n"
        "# The time -1.7 seconds is represented as {sec: -2, nanosec: 3e8}\n"
        "# The time 1.7 seconds is represented as {sec: 1, nanosec: 7e8}\n"
        "uint32 nanosec\n"
    ),
    "diagnostic_msgs/msg/DiagnosticArray": (
        "# This message is used to send diagnostic information about the state of "
        "the robot.\n"
        "std_msgs/Header header # for timestamp\n"
        "DiagnosticStatus[] status # an array of components being reported on\n"
    ),
    "diagnostic_msgs/msg/DiagnosticStatus": (
        "# This message holds the status of an individual component of the robot.\n"
        "\n"
        "# Possible levels of operations.\n"
        "byte OK=0\n"
        "byte WARN=1\n"
        "byte ERROR=2\n"
        "byte STALE=3\n"
        "\n"
        "# Level of operation enumerated above.\n"
        "byte level\n"
        "# A description of the test/component reporting.\n"
        "string name\n"
        "# A description of the status.\n"
        "string message\n"
        "# A hardware unique string.\n"
        "string hardware_id\n"
        "# An array of values associated with the status.\n"
        "KeyValue[] values\n"
        "\n"
    ),
    "diagnostic_msgs/msg/KeyValue": (
        "# What to label this value when viewing.\n"
        "string key\n"
        "# A value to track over time.\n"
        "string value\n"
    ),
    "geometry_msgs/msg/Point": (
        "# This contains the position of a point in free space\n"
        "float64 x\n"
        "float64 y\n"
        "float64 z\n"
    ),
    "geometry_msgs/msg/Pose": (
        "# A representation of pose in free space, composed of position and "
        "orientation.\n"
        "\n"
        "Point position\n"
        "Quaternion orientation\n"
    ),
    "geometry_msgs/msg/PoseStamped": (
        "# A Pose with reference coordinate frame and timestamp\n"
        "\n"
        "std_msgs/Header header\n"
        "Pose pose\n"
    ),
    "geometry_msgs/msg/PoseWithCovariance": (
        "# This represents a pose in free space with uncertainty.\n"
        "\n"
        "Pose pose\n"
        "\n"
        "# Row-major representation of the 6x6 covariance matrix\n"
        "# The orientation parameters use a fixed-axis representation.\n"
        "# In order, the parameters are:\n"
        "# (x, y, z, rotation about X axis, rotation about Y axis, rotation about Z "
        "axis)\n"
        "float64[36] covariance\n"
    ),
    "geometry_msgs/msg/PoseWithCovarianceStamped": (
        "# This expresses an estimated pose with a reference coordinate frame and "
        "timestamp\n"
        "\n"
        "std_msgs/Header header\n"
        "PoseWithCovariance pose\n"
    ),
    "geometry_msgs/msg/Quaternion": (
        "# This represents an orientation in free space in quaternion form.\n"
        "\n"
        "float64 x 0\n"
        "float64 y 0\n"
        "float64 z 0\n"
        "float64 w 1\n"
    ),
    "geometry_msgs/msg/Transform": (
        "# This represents the transform between two coordinate frames in free "
        "space.\n"
        "\n"
        "Vector3 translation\n"
        "Quaternion rotation\n"
    ),
    "geometry_msgs/msg/TransformStamped": (
        "# This expresses a transform from coordinate frame header.frame_id\n"
        "# to the coordinate frame child_frame_id at the time of header.stamp\n"
        "#\n"
        "# This message is mostly used by the\n"
        "# <a href=\"https://docs.ros.org/en/rolling/p/tf2/\">tf2</a> package.\n"
        "# See its documentation for more information.\n"
        "#\n"
        "# The child_frame_id is necessary in addition to the frame_id\n"
        "# in the Header to communicate the full reference for the transform\n"
        "# in a self contained message.\n"
        "\n"
        "# The frame id in the header is used as the reference frame of this "
        "transform.\n"
        "std_msgs/Header header\n"
        "\n"
        "# The frame id of the child frame to which this transform points.\n"
        "string child_frame_id\n"
        "\n"
        "# Translation and rotation in 3-dimensions of child_frame_id from "
        "header.frame_id.\n"
        "Transform transform\n"
    ),
    "geometry_msgs/msg/Twist": (
        "# This expresses velocity in free space broken into its linear and angular "
        "parts.\n"
        "\n"
        "Vector3  linear\n"
        "Vector3  angular\n"
    ),
    "geometry_msgs/msg/TwistWithCovariance": (
        "# This expresses velocity in free space with uncertainty.\n"
        "\n"
        "Twist twist\n"
        "\n"
        "# Row-major representation of the 6x6 covariance matrix\n"
        "# The orientation parameters use a fixed-axis representation.\n"
        "# In order, the parameters are:\n"
        "# (x, y, z, rotation about X axis, rotation about Y axis, rotation about Z "
        "axis)\n"
        "float64[36] covariance\n"
    ),
    "geometry_msgs/msg/Vector3": (
        "# This represents a vector in free space.\n"
        "\n"
        "# This is semantically different than a point.\n"
        "# A vector is always anchored at the origin.\n"
        "# When a transform is applied to a vector, only the rotational component is "
        "applied.\n"
        "\n"
        "float64 x\n"
        "float64 y\n"
        "float64 z\n"
    ),
    "nav_msgs/msg/Odometry": (
        "# This represents an estimate of a position and velocity in free space.\n"
        "# The pose in this message should be specified in the coordinate frame "
        "given by header.frame_id\n"
        "# The twist in this message should be specified in the coordinate frame "
        "given by the child_frame_id\n"
        "\n"
        "# Includes the frame id of the pose parent.\n"
        "std_msgs/Header header\n"
        "\n"
        "# Frame id the pose points to. The twist is in this coordinate frame.\n"
        "string child_frame_id\n"
        "\n"
        "# Estimated pose that is typically relative to a fixed world frame.\n"
        "geometry_msgs/PoseWithCovariance pose\n"
        "\n"
        "# Estimated linear and angular velocity relative to child_frame_id.\n"
        "geometry_msgs/TwistWithCovariance twist\n"
    ),
    "rosgraph_msgs/msg/Clock": (
        "# This message communicates the current time.\n"
        "#\n"
        "# For more information, see "
        "https://design.ros2.org/articles/clock_and_time.html.\n"
        "builtin_interfaces/Time clock\n"
    ),
    "sensor_msgs/msg/CameraInfo": (
        "# This message defines meta information for a camera. It should be in a\n"
        "# camera namespace on topic \"camera_info\" and accompanied by up to five\n"
        "# image topics named:\n"
        "#\n"
        "#   image_raw - raw data from the camera driver, possibly Bayer encoded\n"
        "#   image            - monochrome, distorted\n"
        "#   image_color      - color, distorted\n"
        "#   image_rect       - monochrome, rectified\n"
        "#   image_rect_color - color, rectified\n"
        "#\n"
        "# The image_pipeline contains packages (image_proc, stereo_image_proc)\n"
        "# for producing the four processed image topics from image_raw and\n"
        "# camera_info. The meaning of the camera parameters are described in\n"
        "# detail at http://www.ros.org/wiki/image_pipeline/CameraInfo.\n"
        "#\n"
        "# The image_geometry package provides a user-friendly interface to\n"
        "# common operations using this meta information. If you want to, e.g.,\n"
        "# project a 3d point into image coordinates, we strongly recommend\n"
        "# using image_geometry.\n"
        "#\n"
        "# If the camera is uncalibrated, the matrices D, K, R, P should be left\n"
        "# zeroed out. In particular, clients may assume that K[0] == 0.0\n"
        "# indicates an uncalibrated camera.\n"
        "\n"
        "#######################################################################\n"
        "#                     Image acquisition info                          #\n"
        "#######################################################################\n"
        "\n"
        "# Time of image acquisition, camera coordinate frame ID\n"
        "std_msgs/Header header # Header timestamp should be acquisition time of "
        "image\n"
        "                             # Header frame_id should be optical frame of "
        "camera\n"
        "                             # origin of frame should be optical center of "
        "camera\n"
        "                             # +x should point to the right in the image\n"
        "                             # +y should point down in the image\n"
        "                             # +z should point into the plane of the image\n"
        "\n"
        "\n"
        "#######################################################################\n"
        "#                      Calibration Parameters                         #\n"
        "#######################################################################\n"
        "# These are fixed during camera calibration. Their values will be the #\n"
        "# same in all messages until the camera is recalibrated. Note that    #\n"
        "# self-calibrating systems may \"recalibrate\" frequently.              #\n"
        "#                                                                     #\n"
        "# The internal parameters can be used to warp a raw (distorted) image #\n"
        "# to:                                                                 #\n"
        "#   1. An undistorted image (requires D and K)                        #\n"
        "#   2. A rectified image (requires D, K, R)                           #\n"
        "# The projection matrix P projects 3D points into the rectified image.#\n"
        "#######################################################################\n"
        "\n"
        "# The image dimensions with which the camera was calibrated.\n"
        "# Normally this will be the full camera resolution in pixels.\n"
        "uint32 height\n"
        "uint32 width\n"
        "\n"
        "# The distortion model used. Supported models are listed in\n"
        "# sensor_msgs/distortion_models.hpp. For most cameras, \"plumb_bob\" - a\n"
        "# simple model of radial and tangential distortion - is sufficent.\n"
        "string distortion_model\n"
        "\n"
        "# The distortion parameters, size depending on the distortion model.\n"
        "# For \"plumb_bob\", the 5 parameters are: (k1, k2, t1, t2, k3).\n"
        "float64[] d\n"
        "\n"
        "# Intrinsic camera matrix for the raw (distorted) images.\n"
        "#     [fx  0 cx]\n"
        "# K = [ 0 fy cy]\n"
        "#     [ 0  0  1]\n"
        "# Projects 3D points in the camera coordinate frame to 2D pixel\n"
        "# coordinates using the focal lengths (fx, fy) and principal point\n"
        "# (cx, cy).\n"
        "float64[9]  k # 3x3 row-major matrix\n"
        "\n"
        "# Rectification matrix (stereo cameras only)\n"
        "# A rotation matrix aligning the camera coordinate system to the ideal\n"
        "# stereo image plane so that epipolar lines in both stereo images are\n"
        "# parallel.\n"
        "float64[9]  r # 3x3 row-major matrix\n"
        "\n"
        "# Projection/camera matrix\n"
        "#     [fx'  0  cx' Tx]\n"
        "# P = [ 0  fy' cy' Ty]\n"
        "#     [ 0   0   1   0]\n"
        "# By convention, this matrix specifies the intrinsic (camera) matrix\n"
        "#  of the processed (rectified) image. That is, the left 3x3 portion\n"
        "#  is the normal camera intrinsic matrix for the rectified image.\n"
        "# It projects 3D points in the camera coordinate frame to 2D pixel\n"
        "#  coordinates using the focal lengths (fx', fy') and principal point\n"
        "#  (cx', cy') - these may differ from the values in K.\n"
        "# For monocular cameras, Tx = Ty = 0. Normally, monocular cameras will\n"
        "#  also have R = the identity and P[1:3,1:3] = K.\n"
        "# For a stereo pair, the fourth column [Tx Ty 0]' is related to the\n"
        "#  position of the optical center of the second camera in the first\n"
        "#  camera's frame. We assume Tz = 0 so both cameras are in the same\n"
        "#  stereo image plane. The first camera always has Tx = Ty = 0. For\n"
        "#  the right (second) camera of a horizontal stereo pair, Ty = 0 and\n"
        "#  Tx = -fx' * B, where B is the baseline between the cameras.\n"
        "# Given a 3D point [X Y Z]', the projection (x, y) of the point onto\n"
        "#  the rectified image is given by:\n"
        "#  [u v w]' = P * [X Y Z 1]'\n"
        "#         x = u / w\n"
        "#         y = v / w\n"
        "#  This holds for both images of a stereo pair.\n"
        "float64[12] p # 3x4 row-major matrix\n"
        "\n"
        "\n"
        "#######################################################################\n"
        "#                      Operational Parameters                         #\n"
        "#######################################################################\n"
        "# These define the image region actually captured by the camera       #\n"
        "# driver. Although they affect the geometry of the output image, they #\n"
        "# may be changed freely without recalibrating the camera.             #\n"
        "#######################################################################\n"
        "\n"
        "# Binning refers here to any camera setting which combines rectangular\n"
        "#  neighborhoods of pixels into larger \"super-pixels.\" It reduces the\n"
        "#  resolution of the output image to\n"
        "#  (width / binning_x) x (height / binning_y).\n"
        "# The default values binning_x = binning_y = 0 is considered the same\n"
        "#  as binning_x = binning_y = 1 (no subsampling).\n"
        "uint32 binning_x\n"
        "uint32 binning_y\n"
        "\n"
        "# Region of interest (subwindow of full camera resolution), given in\n"
        "#  full resolution (unbinned) image coordinates. A particular ROI\n"
        "#  always denotes the same window of pixels on the camera sensor,\n"
        "#  regardless of binning settings.\n"
        "# The default setting of roi (all values 0) is considered the same as\n"
        "#  full resolution (roi.width = width, roi.height = height).\n"
        "RegionOfInterest roi\n"
    ),
    "sensor_msgs/msg/Image": (
        "# This message contains an uncompressed image\n"
        "# (0, 0) is at top-left corner of image\n"
        "\n"
        "std_msgs/Header header # Header timestamp should be acquisition time of "
        "image\n"
        "                             # Header frame_id should be optical frame of "
        "camera\n"
        "                             # origin of frame should be optical center of "
        "cameara\n"
        "                             # +x should point to the right in the image\n"
        "                             # +y should point down in the image\n"
        "                             # +z should point into to plane of the image\n"
        "                             # If the frame_id here and the frame_id of the "
        "CameraInfo\n"
        "                             # message associated with the image conflict\n"
        "                             # the behavior is undefined\n"
        "\n"
        "uint32 height                # image height, that is, number of rows\n"
        "uint32 width                 # image width, that is, number of columns\n"
        "\n"
        "# The legal values for encoding are in file "
        "include/sensor_msgs/image_encodings.hpp\n"
        "# If you want to standardize a new string format, join\n"
        "# ros-users@lists.ros.org and send an email proposing a new encoding.\n"
        "\n"
        "string encoding       # Encoding of pixels -- channel meaning, ordering, "
        "size\n"
        "                      # taken from the list of strings in "
        "include/sensor_msgs/image_encodings.hpp\n"
        "\n"
        "uint8 is_bigendian    # is this data bigendian?\n"
        "uint32 step           # Full row length in bytes\n"
        "uint8[] data          # actual matrix data, size is (step * rows)\n"
    ),
    "sensor_msgs/msg/RegionOfInterest": (
        "# This message is used to specify a region of interest within an image.\n"
        "#\n"
        "# When used to specify the ROI setting of the camera when the image was\n"
        "# taken, the height and width fields should either match the height and\n"
        "# width fields for the associated image; or height = width = 0\n"
        "# indicates that the full resolution image was captured.\n"
        "\n"
        "uint32 x_offset  # Leftmost pixel of the ROI\n"
        "                 # (0 if the ROI includes the left edge of the image)\n"
        "uint32 y_offset  # Topmost pixel of the ROI\n"
        "                 # (0 if the ROI includes the top edge of the image)\n"
        "uint32 height    # Height of ROI\n"
        "uint32 width     # Width of ROI\n"
        "\n"
        "# True if a distinct rectified ROI should be calculated from the \"raw\"\n"
        "# ROI in this message. Typically this should be False if the full image\n"
        "# is captured (ROI not used), and True if a subwindow is captured (ROI\n"
        "# used).\n"
        "bool do_rectify\n"
    ),
    "std_msgs/msg/Header": (
        "# Standard metadata for higher-level stamped data types.\n"
        "# This is generally used to communicate timestamped data\n"
        "# in a particular coordinate frame.\n"
        "\n"
        "# Two-integer timestamp that is expressed as seconds and nanoseconds.\n"
        "builtin_interfaces/Time stamp\n"
        "\n"
        "# Transform frame with which this data is associated.\n"
        "string frame_id\n"
    ),
    "tf2_msgs/msg/TFMessage": (
        "geometry_msgs/TransformStamped[] transforms\n"
    ),
}

#: RIHS01 type hashes of the root types, from the rosidl-generated
#: ``share/<pkg>/msg/<Type>.json`` files of Jazzy (TFMessage: rosbags' Jazzy type store).
TYPE_HASHES: dict[str, str] = {
    "sensor_msgs/msg/Image":
        "RIHS01_d31d41a9a4c4bc8eae9be757b0beed306564f7526c88ea6a4588fb9582527d47",
    "sensor_msgs/msg/CameraInfo":
        "RIHS01_b3dfd68ff46c9d56c80fd3bd4ed22c7a4ddce8c8348f2f59c299e73118e7e275",
    "geometry_msgs/msg/PoseStamped":
        "RIHS01_10f3786d7d40fd2b54367835614bff85d4ad3b5dab62bf8bca0cc232d73b4cd8",
    "geometry_msgs/msg/PoseWithCovarianceStamped":
        "RIHS01_26432f9803e43727d3c8f668d1fdb3c630f548af631e2f4e31382371bfea3b6e",
    "diagnostic_msgs/msg/DiagnosticArray":
        "RIHS01_5a8a36efb05fb25070fa0fb3810290c0e6cd4862b54a8fb975a1ee8dc55a333e",
    "nav_msgs/msg/Odometry":
        "RIHS01_3cc97dc7fb7502f8714462c526d369e35b603cfc34d946e3f2eda2766dfec6e0",
    "tf2_msgs/msg/TFMessage":
        "RIHS01_e369d0f05a23ae52508854b66f6aa0437f3449d652e8cbf22d5abe85d020f087",
    "rosgraph_msgs/msg/Clock":
        "RIHS01_692f7a66e93a3c83e71765d033b60349ba68023a8c689a79e48078bcb5c58564",
}


def canonical_type(name: str) -> str:
    """``pkg/msg/Type`` for ``pkg/Type`` or ``pkg/msg/Type``; raises ValueError otherwise."""
    parts = name.split("/")
    if len(parts) == 2 or (len(parts) == 3 and parts[1] == "msg"):
        return f"{parts[0]}/msg/{parts[-1]}"
    raise ValueError(f"message type {name!r} is not of the form pkg/msg/Type")


def msg_dependencies(text: str, package: str) -> list[str]:
    """Non-primitive field types of a ``.msg`` text, sorted, as written (``pkg/Type``)."""
    found = set()
    for match in _FIELD_TYPE.finditer(text):
        word = match.group(1)
        if word not in _PRIMITIVES:
            found.add(word if "/" in word else f"{package}/{word}")
    return sorted(found)


def full_definition(type_name: str, msg_files: dict[str, str] | None = None) -> str:
    """The ``ros2msg`` schema text rosbag2 writes for ``type_name`` (e.g. sensor_msgs/msg/Image).

    ``msg_files`` maps ``pkg/msg/Type`` to ``.msg`` texts (default: the Jazzy texts kept in
    this module). Raises KeyError naming a type whose ``.msg`` text is unknown.
    """
    files = _MSG_FILES if msg_files is None else msg_files
    seen: set[str] = set()

    def text_of(name: str) -> str:
        key = canonical_type(name)
        if key not in files:
            raise KeyError(f"no .msg definition for {name!r} (needed by {type_name})")
        return files[key]

    def append(name: str) -> str:
        text = text_of(name)
        result = text
        for dep in msg_dependencies(text, name.split("/")[0]):
            if dep not in seen:
                seen.add(dep)
                result += f"\n{SEPARATOR}\nMSG: {dep}\n" + append(dep)
        return result

    return append(type_name)


@cache
def schema_text(type_name: str) -> str:
    """Cached :func:`full_definition` of a type kept in this module."""
    return full_definition(type_name)


def type_hash(type_name: str) -> str:
    """RIHS01 hash of a root type, "" when not known (rosbag2 then leaves the field empty)."""
    return TYPE_HASHES.get(canonical_type(type_name), "")


def msg_files_from_share(share_dirs: list[Path], type_names: list[str]) -> dict[str, str]:
    """``.msg`` texts of ``type_names`` and their dependencies read from ROS ``share`` folders.

    Used to check the texts above against an installation; raises FileNotFoundError naming
    the missing ``.msg`` file.
    """
    out: dict[str, str] = {}
    todo = [canonical_type(t) for t in type_names]
    while todo:
        name = todo.pop()
        if name in out:
            continue
        pkg, _, base = name.split("/")
        paths = [Path(d) / pkg / "msg" / f"{base}.msg" for d in share_dirs]
        path = next((p for p in paths if p.is_file()), None)
        if path is None:
            raise FileNotFoundError(f"{name}: none of {[str(p) for p in paths]} exists")
        out[name] = path.read_text(encoding="utf-8")
        todo += [canonical_type(d) for d in msg_dependencies(out[name], pkg)]
    return out
