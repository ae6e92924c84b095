# Training profiles of `structpose train --profile NAME`, generated from
# structpose_ros/training/config.py (PROFILES), the source of truth:
#   structpose train --write-profiles config/train_profiles.yaml
# A file passed with --config holds any subset of these fields (plus an optional
# `profile: NAME` to start from); flags override both. The fields of `model` and
# `solver` may also be given by their flat keys, the names of their flags
# (`input_width: 160`, `solver: kabsch`, `solver_iterations: 5`).
paper:
  model:
    input_width: 640
    input_height: 480
    scene_channels: 256
    scene_kernel: 3
    decoder_mid16: 128
    decoder_mid8: 64
    depth_head16_channels: 256
    depth_head8_channels: 128
    weight_channels:
    - 64
    - 128
    - 512
    padding_mode: zeros
  seed: 0
  batch_size: 4
  workers: 0
  precision: auto
  stage1_epochs: 50
  stage1_lr: 0.0001
  stage1_schedule: step
  stage1_lr_step_epochs: 20
  stage1_lr_gamma: 0.1
  alpha_half_depth: 0.5
  mask_loss: false
  stage1_time_budget_s: 0.0
  stage2_epochs: 10
  stage2_lr_weights: 0.001
  stage2_lr_other: 1.0e-06
  stage2_schedule: constant
  stage2_time_budget_s: 0.0
  solver:
    name: robust
    iterations: 3
    scale_m: 0.05
    depth_prior: .inf
  stage2_through_solver: false
  weight_decay: 0.0
  grad_clip_norm: 0.0
  cosine_floor: 0.01
  jitter_brightness: 0.0
  jitter_contrast: 0.0
  jitter_saturation: 0.0
  jitter_white_balance: 0.0
  jitter_gamma: 0.0
  shift_max_px: 0
  shift_stage2: true
  rotate_probability: 0.5
  rotate_max_deg: 0.0
  novel_view_probability: 0.0
  novel_view_probability_stage2: 0.0
  novel_view_shift_m: 0.3
  novel_view_height_m: 0.1
  novel_view_yaw_deg: 25.0
  novel_view_pitch_deg: 10.0
  novel_view_roll_deg: 5.0
  keep_checkpoints: 2
  save_geometry_model: false
  model_storage: float16
  cache_frames: true
  backbone_weights: ''
  init_from: ''
cpu:
  model:
    input_width: 160
    input_height: 120
    scene_channels: 256
    scene_kernel: 3
    decoder_mid16: 128
    decoder_mid8: 64
    depth_head16_channels: 256
    depth_head8_channels: 128
    weight_channels:
    - 64
    - 128
    - 512
    padding_mode: zeros
  seed: 0
  batch_size: 8
  workers: 0
  precision: auto
  stage1_epochs: 30
  stage1_lr: 0.0003
  stage1_schedule: cosine
  stage1_lr_step_epochs: 20
  stage1_lr_gamma: 0.1
  alpha_half_depth: 0.5
  mask_loss: false
  stage1_time_budget_s: 0.0
  stage2_epochs: 10
  stage2_lr_weights: 0.001
  stage2_lr_other: 1.0e-05
  stage2_schedule: cosine
  stage2_time_budget_s: 0.0
  solver:
    name: robust
    iterations: 3
    scale_m: 0.05
    depth_prior: .inf
  stage2_through_solver: false
  weight_decay: 0.0
  grad_clip_norm: 0.0
  cosine_floor: 0.01
  jitter_brightness: 0.3
  jitter_contrast: 0.3
  jitter_saturation: 0.3
  jitter_white_balance: 0.0
  jitter_gamma: 0.0
  shift_max_px: 24
  shift_stage2: true
  rotate_probability: 0.5
  rotate_max_deg: 0.0
  novel_view_probability: 0.0
  novel_view_probability_stage2: 0.0
  novel_view_shift_m: 0.3
  novel_view_height_m: 0.1
  novel_view_yaw_deg: 25.0
  novel_view_pitch_deg: 10.0
  novel_view_roll_deg: 5.0
  keep_checkpoints: 2
  save_geometry_model: false
  model_storage: float16
  cache_frames: true
  backbone_weights: ''
  init_from: ''
demo:
  model:
    input_width: 160
    input_height: 120
    scene_channels: 256
    scene_kernel: 3
    decoder_mid16: 128
    decoder_mid8: 64
    depth_head16_channels: 256
    depth_head8_channels: 128
    weight_channels:
    - 64
    - 128
    - 512
    padding_mode: zeros
  seed: 0
  batch_size: 8
  workers: 0
  precision: auto
  stage1_epochs: 12
  stage1_lr: 0.0003
  stage1_schedule: cosine
  stage1_lr_step_epochs: 20
  stage1_lr_gamma: 0.1
  alpha_half_depth: 0.5
  mask_loss: false
  stage1_time_budget_s: 0.0
  stage2_epochs: 4
  stage2_lr_weights: 0.001
  stage2_lr_other: 1.0e-05
  stage2_schedule: cosine
  stage2_time_budget_s: 0.0
  solver:
    name: robust
    iterations: 3
    scale_m: 0.05
    depth_prior: .inf
  stage2_through_solver: false
  weight_decay: 0.0
  grad_clip_norm: 0.0
  cosine_floor: 0.01
  jitter_brightness: 0.3
  jitter_contrast: 0.3
  jitter_saturation: 0.3
  jitter_white_balance: 0.0
  jitter_gamma: 0.0
  shift_max_px: 24
  shift_stage2: true
  rotate_probability: 0.5
  rotate_max_deg: 0.0
  novel_view_probability: 0.0
  novel_view_probability_stage2: 0.0
  novel_view_shift_m: 0.3
  novel_view_height_m: 0.1
  novel_view_yaw_deg: 25.0
  novel_view_pitch_deg: 10.0
  novel_view_roll_deg: 5.0
  keep_checkpoints: 2
  save_geometry_model: false
  model_storage: float16
  cache_frames: true
  backbone_weights: ''
  init_from: ''
