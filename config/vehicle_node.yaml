# Parameters of emiff_vehicle_node (defaults shown).
#   python -m emiff_vehicle_node --ros-args --params-file config/vehicle_node.yaml
emiff_vehicle_node:
  ros__parameters:
    checkpoint: ""            # "" = the shipped lite checkpoint
    preset: ""                # "" = the checkpoint's; otherwise must equal it
    device: cpu
    fast: true                # the exact fast path (BN folding, channels_last, jit; = eager within 1e-4)
    bf16: false               # conv-heavy modules in bf16: faster, NOT exact (docs/realtime.md); needs fast
    max_age_ms: 200.0         # a feature is usable for a vehicle frame when |stamp difference| <= this
    wait_ms: 300.0            # how long a vehicle frame waits for a not-yet-used feature before it goes on
                              # (re-using the newest one within max_age, else vehicle-only)
    threads: 0                # torch threads of the model thread, 0 = every core this process may use
    sync_queue: 10            # frames waiting for image + camera_info + camera pose + vehicle pose
    image_topic: /vehicle/camera/image/compressed
    camera_info_topic: /vehicle/camera/camera_info
    camera_pose_topic: /vehicle/camera/pose
    pose_topic: /vehicle/pose
    feature_topic: /infrastructure/emiff/feature
    detections_topic: /vehicle/emiff/detections
    diagnostics_topic: /diagnostics
