# Parameters of the structpose_ros 'relocalize' node, with their defaults.
# Generated from structpose_ros/node/config.py (PARAMETERS); a test keeps them equal.
# Use: relocalize --ros-args --params-file config/relocalize.yaml -p model_path:=model.pt
# Parameters marked (read-only) are fixed when the node starts; the others can be
# changed at run time (ros2 param set), and a bad value is refused by name.
/**/relocalize:  # this node's name in any namespace
  ros__parameters:
    # Checkpoint file written by 'structpose train' (required), or a map set file (.yaml:
    # several checkpoints, each frame posed by the map whose quality is highest; README, 'Map
    # sets'). (read-only)
    model_path: ''
    # With a map set: the maps that may answer, comma-separated names (the floor the robot knows
    # it is on); '' = all.
    map_hint: ''
    # Where the model runs: auto (CUDA if available, else CPU) | cpu | cuda | cuda:N.
    # (read-only)
    device: auto
    # The network's arithmetic: float32 = float32 everywhere (the reference); bfloat16 =
    # bfloat16 autocast of the network (CPUs with amx_bf16/avx512_bf16, GPUs); float16 = float16
    # autocast of the network (CUDA only); int8 = int8 image part (post-training quantisation,
    # x86 CPUs with AVX2; the checkpoint needs 'structpose quantize' once); auto = bfloat16
    # where the CPU has amx_bf16 or the GPU supports it, float16 on other GPUs, int8 on another
    # AVX2 CPU whose checkpoint's int8 calibration passed its agreement check, else bfloat16
    # where the CPU has avx512_bf16, else float32. The pose solver always runs in float64; the
    # choice is logged and on /diagnostics. (read-only)
    precision: auto
    # frame_id of ~/pose and ~/pose_with_covariance: the robot's z-up map frame.
    map_frame: map
    # Pose of the model's scene frame in the map frame, [x, y, z, qx, qy, qz, qw] (metres, unit
    # quaternion): X_map = scene_to_map * X_scene.
    scene_to_map: [0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 1.0]
    # Pose of the camera optical frame in the robot's base frame, [x, y, z, qx, qy, qz, qw];
    # ~/pose_with_covariance then carries the base pose. Empty: it carries the camera's pose.
    camera_to_base: []
    # QoS of the image and camera_info subscriptions: sensor_data = best effort, keep last 5
    # (rclpy qos_profile_sensor_data; what most camera drivers offer); reliable = reliable, keep
    # last 10 (what rosbag2's player and structpose play offer). (read-only)
    qos: sensor_data
    # How images arrive: raw = sensor_msgs/Image on image; compressed =
    # sensor_msgs/CompressedImage (jpeg or png) on <image>/compressed, the name image_transport
    # gives it (remap image, not image/compressed). (read-only)
    image_transport: raw
    # Pose solver: '' = the checkpoint's (chosen on validation frames when it was trained;
    # robust for checkpoints that store none); kabsch = one weighted Kabsch alignment (the
    # paper); robust = Kabsch then Cauchy re-weighted steps (structpose_ros.model.solver). The
    # covariance factors are the checkpoint's for that solver. (read-only)
    solver: ''
    # Frames whose quality lies below this publish no pose; they are counted as low_quality.
    # Quality is the checkpoint's calibrated confidence where it has one (the probability that
    # the pose lies within 10 cm / 10 deg of the truth), else the figure mean weight x
    # exp(-weighted RMS residual / 0.1 m); both in [0, 1].
    min_quality: 0.1
    # Calibration factor k_pos of the position block of the published covariance, k_pos * S (see
    # structpose_ros.core.covariance). 0: the checkpoint's fitted value (extra.covariance_scale,
    # written by 'structpose calibrate'), else the built-in default.
    position_covariance_scale: 0.0
    # Calibration factor k_rot of the rotation block, k_rot * C_rot; 0: the checkpoint's, else
    # the built-in default.
    rotation_covariance_scale: 0.0
    # Largest relative difference between the live camera (K scaled to the network input, and
    # the aspect ratio) and the checkpoint's training camera before a throttled warning:
    # |dfx|/fx, |dfy|/fy, |dcx|/width, |dcy|/height, |d aspect|/aspect.
    intrinsics_tolerance: 0.05
    # Undistort images whose CameraInfo has non-zero distortion (plumb_bob, rational_polynomial,
    # equidistant) before the model, keeping K. False: such frames are refused.
    rectify: false
    # Build and publish ~/debug/* even when nobody subscribes (they are otherwise built only for
    # subscribers).
    debug_images: false
    # Also publish the raw maps as 32FC1 on ~/debug/depth_raw, ~/debug/weights_raw,
    # ~/debug/endpoint_error_raw.
    debug_raw: false
    # Depth (metres) drawn at full brightness in ~/debug/depth.
    debug_max_depth: 6.0
    # Seconds between /diagnostics messages. (read-only)
    diagnostics_period: 1.0
    # /diagnostics says WARN when frames arrive but no pose was published for this long
    # (seconds), with the refusal reasons and the quality seen.
    diagnostics_no_pose_s: 10.0
    # /diagnostics says ERROR when no image arrived for this long (seconds; from the start,
    # too).
    diagnostics_no_frames_s: 5.0
    # Seconds between two warnings for the same reason.
    log_throttle: 5.0
    # An image that arrives before any CameraInfo of its frame_id waits this long (seconds) for
    # one, then is refused as no_camera_info.
    camera_info_wait_s: 0.5
    # CameraInfo messages kept, one per frame_id, the least recently used evicted first (counted
    # as camera_info_evicted). (read-only)
    camera_info_cache_size: 16
    # Also subscribe to depth (remap it), a depth image registered to the colour camera (same
    # frame_id and field of view); measured depth replaces the predicted one where valid. A
    # frame without a depth within depth_tolerance_s is posed from RGB alone (both counted).
    # (read-only)
    depth: false
    # How depth arrives: raw = sensor_msgs/Image (16UC1 millimetres or 32FC1 metres) on depth;
    # compressedDepth = sensor_msgs/CompressedImage (compressed_depth_image_transport, PNG) on
    # <depth>/compressedDepth. (read-only)
    depth_transport: raw
    # Largest stamp difference (seconds) between an image and the depth paired with it.
    depth_tolerance_s: 0.02
    # Topic of the initial pose (geometry_msgs/PoseWithCovarianceStamped, base frame in
    # map_frame) published on a ~/trigger_initial_pose call or by the automatic mode.
    # (read-only)
    initial_pose_topic: /initialpose
    # A ~/trigger_initial_pose call fails (with the reason) when no frame passes min_quality
    # within this many seconds.
    initial_pose_timeout_s: 5.0
    # Automatic mode: also publish an initial pose by itself, at most once per
    # initial_pose_period_s, only above initial_pose_min_quality, only past the consistency
    # gate, and only when it disagrees with the robot's estimate on robot_pose_topic.
    initial_pose_auto: false
    # Automatic mode: seconds between two initial poses at least.
    initial_pose_period_s: 30.0
    # Automatic mode: the quality a pose needs.
    initial_pose_min_quality: 0.3
    # Automatic mode: publish only when the pose is farther than this (metres) from the robot's
    # estimate...
    initial_pose_disagreement_m: 0.5
    # ...or turned more than this (degrees).
    initial_pose_disagreement_deg: 15.0
    # The robot's own estimate of its base pose in map_frame
    # (geometry_msgs/PoseWithCovarianceStamped; AMCL's /amcl_pose), read by the automatic mode;
    # one older than 10 s counts as none, and so does one in another frame than the pose's (a
    # map set's other map; an empty frame_id is map_frame). (read-only)
    robot_pose_topic: /amcl_pose
    # Consistency gate on ~/pose and ~/pose_with_covariance: off = every pose that passes
    # min_quality is published; consecutive = published when the last k poses agree with each
    # other; odom = published when it agrees with the last published pose moved by the odometry
    # (odom subscribes to odom, nav_msgs/Odometry). Refusals count as rejected_inconsistent.
    # (read-only)
    gate: 'off'
    # Gate: largest position disagreement (metres). (read-only)
    gate_position_m: 0.5
    # Gate: largest rotation disagreement (degrees). (read-only)
    gate_rotation_deg: 15.0
    # Gate: poses that must agree with each other (the consecutive mode, and the odom mode
    # without an anchor or to replace one). (read-only)
    gate_consecutive: 3
    # Gate, odom mode: position allowance per metre travelled since the anchor (odometry drift).
    # (read-only)
    gate_drift: 0.1
    # Gate, odom mode: largest stamp difference (seconds) between an image and the odometry
    # message used for it.
    odom_tolerance_s: 0.1
