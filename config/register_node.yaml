# Defaults for the vrhcf registration node, for a depth camera (source) and a LiDAR (target).
# Load with: ros2 run vrhcf_ros register_node --ros-args --params-file register_node.yaml
# Every parameter is described by `ros2 param describe /vrhcf_register <name>`; the
# source.* / target.* preprocessing parameters default to the preset's values when left out.
/**:
  ros__parameters:
    mode: continuous            # continuous | on_demand | calibrate
    preset: auto                # auto (fast where bf16 runs or a GPU, lite on float32-only CPUs) | fast | lite | outdoor | paper | handcrafted
    device: auto                # auto | cpu | cuda
    weights: ""                 # empty: the weights shipped for the preset
    torch_threads: 1            # 0: torch default (one per core); 1 is faster on a shared CPU
    warmup: true
    seed: 0

    # Inputs: sensor-data QoS (best effort) accepts best-effort and reliable publishers.
    reliable_input: false
    input_queue_depth: 5
    sync_slop: 0.05             # s between paired source and target stamps
    pair_queue_size: 10
    pair_reuse: false           # true: a cloud may pair again with later clouds of the other stream

    # Registration: each cloud is described once (cached per message). feature_threads: 2
    # describes a pair's two clouds at once; pipeline: true also describes the newest pair while
    # the previous one is matched (on 2 cores it slowed every stage: higher latency).
    # max_keypoints caps the larger cloud's keypoints (0 = the preset's 3000): 1000 is the knee of
    # RR against time (benchmarks/bench_register.py keypoints; vrhcf_core/weights/MODEL_CARD.md).
    max_keypoints: 1000
    pipeline: false
    registration_threads: 1     # 2: two registrations in flight, more pairs/s, higher latency
    feature_threads: 2
    feature_cache.max_clouds: 3 # described clouds kept per input
    feature_cache.max_mb: 128.0

    # Bad-input rejection.
    min_input_points: 100
    max_input_points: 2000000   # width x height, checked before decoding
    max_future_stamp_s: 5.0
    warn_period_s: 5.0

    # Acceptance: these configure the library's AcceptanceConfig, the one gate (the node does
    # not judge quality again). confidence is the calibrated probability that the pose is right.
    min_inliers: 10
    min_inlier_ratio: 0.0
    min_confidence: 0.8

    # Outputs.
    # tf (needs tf2_ros and tf2_msgs, present in a ROS install). A committed calibration
    # parent_frame -> child_frame (or tf_child_frame) on /tf_static, once per commit.
    # Other modes: each accepted result on /tf, only to tf_child_frame and only when it is set.
    # An edge whose child already has another parent in tf is refused (see /diagnostics).
    publish_tf: true
    tf_child_frame: ""          # e.g. camera_link_vrhcf; "" = calibration.child_frame
    publish_aligned_points: false
    max_marker_lines: 200
    diagnostics_period_s: 1.0
    register_timeout_s: 120.0

    # Depth camera: trust 0.4 .. 4.5 m.
    source:
      voxel_size_m: 0.05
      min_range_m: 0.4
      max_range_m: 4.5
      max_points: 60000
    # LiDAR: skip the robot body, keep the part of the scene the camera can overlap.
    target:
      voxel_size_m: 0.05
      min_range_m: 0.5
      max_range_m: 12.0
      max_points: 60000

    # Calibration mode (rigidly mounted sensors).
    # The rig's file ("" = $ROS_HOME/vrhcf/[<namespace>/]<parent_frame>__<child_frame>.yaml when
    # both frames are set, else $ROS_HOME/vrhcf/[<namespace>/]<node name>.yaml): a commit writes
    # it and the URDF joint beside it, the node restores it at start.
    calibration_file: ""
    # A rig standing still: accumulate this many pairs per sensor (voxel means on the grid
    # below) into one registration (calibrate mode); 1 = every pair on its own.
    calibrate_sweeps: 1
    calibrate_sweep_voxel_m: 0.05
    # Two LiDARs of one rig: refine each pose by point-to-plane ICP on the scene's surfaces at
    # full resolution (with preset: outdoor; vrhcf_core/weights/MODEL_CARD.md, "Rig pairs").
    structure_refine: false
    calibration:
      # calibrate mode proposes; ~/commit_calibration (or auto_commit: the first converged
      # estimate of a run) puts it on /tf_static once and writes the files.
      auto_commit: false
      # Frames the result is stated in (saved file, URDF joint, tf); "" = the target / source
      # cloud's frame. E.g. parent_frame: lidar_link, child_frame: camera_link (the camera's
      # root, without a parent yet); the chains to the clouds' frames are looked up in tf.
      parent_frame: ""
      child_frame: ""
      min_samples: 10
      max_samples: 500
      outlier_mad_scale: 3.0
      rotation_floor_deg: 1.0
      translation_floor_m: 0.02
      rotation_tolerance_deg: 0.5
      translation_tolerance_m: 0.01
