# Parameters of emiff_vehicle_node (defaults shown).
#   python -m emiff_vehicle_node --ros-args --params-file config/vehicle_node.yaml
emiff_vehicle_node:
  ros__parameters:
    checkpoint: ""            # "" = the shipped lite checkpoint
    preset: ""                # "" = the checkpoint's; otherwise must equal it
    device: cpu
    max_age_ms: 200.0         # a feature is usable for a vehicle frame when |stamp difference| <= this
    wait_ms: 300.0            # how long a vehicle frame waits for a not-yet-used feature before it goes on
                              # (re-using the newest one within max_age, else vehicle-only)
    threads: 0
    sync_queue: 10            # frames waiting for image + camera_info + camera pose + vehicle pose
    image_topic: /vehicle/camera/image/compressed
    camera_info_topic: /vehicle/camera/camera_info
    camera_pose_topic: /vehicle/camera/pose
    pose_topic: /vehicle/pose
    feature_topic: /infrastructure/emiff/feature
    detections_topic: /vehicle/emiff/detections
    diagnostics_topic: /diagnostics
    trusted_keys: ""          # "" = accept unsigned features; else comma-separated .pub files: signed features only
    replay_window_ms: 2000.0  # with trusted_keys: refuse a feature this much older than the newest of its key, or seen
