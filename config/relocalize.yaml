# Parameters of the structpose_ros 'relocalize' node, with their defaults.
# Generated from structpose_ros/node/config.py (PARAMETERS); a test keeps them equal.
# Use: relocalize --ros-args --params-file config/relocalize.yaml -p model_path:=model.pt
# Parameters marked (read-only) are fixed when the node starts; the others can be
# changed at run time (ros2 param set), and a bad value is refused by name.
/**/relocalize:  # this node's name in any namespace
  ros__parameters:
    # Checkpoint file written by 'structpose train' (required). (read-only)
    model_path: ''
    # Where the model runs: auto (CUDA if available, else CPU) | cpu | cuda | cuda:N.
    # (read-only)
    device: auto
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
    # kabsch for checkpoints that store none); kabsch = one weighted Kabsch alignment (the
    # paper); robust = Kabsch then Cauchy re-weighted steps (structpose_ros.model.solver). The
    # covariance factors are the checkpoint's for that solver. (read-only)
    solver: ''
    # Frames whose quality (in [0, 1], mean weight x exp(-weighted RMS residual / 0.1 m)) lies
    # below this publish no pose; they are counted as low_quality.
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
    # Seconds between two warnings for the same reason.
    log_throttle: 5.0
