# Parameters of emiff_infra_node (defaults shown). Keyed `/**` so that the file applies whatever the node's
# name or namespace (`-r __ns:=/rsu7`, `-r __node:=rsu7_infra`):
#   python -m emiff_infra_node --ros-args --params-file config/infra_node.yaml
#   python -m emiff_infra_node --ros-args -r __ns:=/rsu7 --params-file config/infra_node.yaml
# Topics are relative names (infrastructure/camera/image/compressed, infrastructure/camera/camera_info,
# infrastructure/camera/pose [+ vehicle/pose with wire boxes] -> infrastructure/emiff/feature), so a namespace
# moves them all; remap one with
# -r infrastructure/emiff/feature:=/site/feature. /diagnostics stays absolute (the ROS convention).
# A wrong type or value stops the node with one line and exit code 2; wire and zstd can change at run time.
/**:
  ros__parameters:
    checkpoint: ""            # "" = the shipped lite checkpoint (emiff_core/checkpoints/lite_synthetic.pt)
    preset: ""                # "" = the checkpoint's; otherwise must equal it (paper | lite | tiny)
    device: cpu               # cpu | cuda | cuda:1
    fast: true                # the exact fast path (BN folding, channels_last, jit; = eager within 1e-4)
    bf16: false               # conv-heavy modules in bf16: faster, NOT exact (docs/realtime.md); needs fast
    wire: fp32                # fp32 (paper) | fp16 | int8-per-tensor | int8-per-channel   (runtime)
                              # | boxes: late fusion, an inf_only checkpoint's boxes (start-up only; docs/nodes.md)
    zstd: false               # lossless zstd on the tensor payload                        (runtime)
    threads: 0                # torch intra-op threads, 0 = every core this process may use
    sensor_qos: best_effort   # best_effort matches RELIABLE and BEST_EFFORT publishers; reliable: lossless replays
    frame_id: infrastructure_camera   # header.frame_id of the feature messages
    sign_key: ""              # "" = unsigned frames; a private key from `emiff keygen` signs every frame (docs/reliability.md)
    pose_wait_ms: 100.0       # wire boxes: how long an image waits for the vehicle pose nearest its stamp
    max_pose_age_ms: 200.0    # wire boxes: a vehicle pose further than this from the image stamp is not used
