# Parameters of emiff_vehicle_node (defaults shown). Keyed `/**` so that the file applies whatever the node's
# name or namespace:
#   python -m emiff_vehicle_node --ros-args --params-file config/vehicle_node.yaml
#   python -m emiff_vehicle_node --ros-args -r __ns:=/car3 --params-file config/vehicle_node.yaml \
#       -r infrastructure/emiff/feature:=/rsu7/infrastructure/emiff/feature
# Topics are relative: vehicle/camera/image/compressed, vehicle/camera/camera_info, vehicle/camera/pose,
# vehicle/pose, infrastructure/emiff/feature -> vehicle/emiff/detections; /diagnostics is absolute.
# A wrong type or value stops the node with one line and exit code 2; (runtime) ones can change while it runs.
/**:
  ros__parameters:
    checkpoint: ""            # "" = the shipped lite checkpoint
    preset: ""                # "" = the checkpoint's; otherwise must equal it
    device: cpu
    fast: true                # the exact fast path (BN folding, channels_last, jit; = eager within 1e-4)
    bf16: false               # conv-heavy modules in bf16: faster, NOT exact (docs/realtime.md); needs fast
    threads: 0                # torch threads of the model thread, 0 = every core this process may use
    ahead: false              # compute a frame's image stage / a feature's scales as each arrives (same numbers;
                              # for a node on its own cores, not sharing them with the infrastructure node)
    max_age_ms: 200.0         # a feature serves a vehicle frame when |stamp difference| <= this   (runtime)
    wait_ms: 300.0            # how long a frame waits for a not-yet-used feature before it goes on
                              # (re-using the newest one within max_age, else vehicle-only)     (runtime)
    max_pose_gap_ms: 250.0    # the vehicle poses around an image stamp may be this far apart     (runtime)
    pose_wait_ms: 200.0       # how long an image waits for a vehicle pose at or after its stamp  (runtime)
    pose_buffer: 400          # vehicle poses kept (4 s at 100 Hz)
    sensor_qos: best_effort   # best_effort matches RELIABLE and BEST_EFFORT publishers; reliable: lossless replays
    frame_id: vehicle_lidar   # frame of the detections
    trusted_keys: ""          # "" = accept unsigned features; else comma-separated .pub files: signed features only
    replay_window_ms: 2000.0  # with trusted_keys: refuse a feature this much older than the newest of its key, or seen
