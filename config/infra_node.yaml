# Parameters of emiff_infra_node (defaults shown).
#   python -m emiff_infra_node --ros-args --params-file config/infra_node.yaml
# Topic names can also be remapped: --ros-args -r /infrastructure/emiff/feature:=/rsu7/feature
emiff_infra_node:
  ros__parameters:
    checkpoint: ""            # "" = the shipped lite checkpoint (emiff_core/checkpoints/lite_synthetic.pt)
    preset: ""                # "" = the checkpoint's; otherwise must equal it (paper | lite | tiny)
    device: cpu               # cpu | cuda | cuda:1
    fast: true                # the exact fast path (BN folding, channels_last, jit; = eager within 1e-4)
    bf16: false               # conv-heavy modules in bf16: faster, NOT exact (docs/realtime.md); needs fast
    wire: fp32                # fp32 (paper) | fp16 | int8-per-tensor | int8-per-channel
    zstd: false               # lossless zstd on the tensor payload
    threads: 0                # torch intra-op threads, 0 = every core this process may use
    sync_queue: 10            # frames (stamps) waiting for image + camera_info + pose before the oldest is dropped
    image_topic: /infrastructure/camera/image/compressed
    camera_info_topic: /infrastructure/camera/camera_info
    pose_topic: /infrastructure/camera/pose
    feature_topic: /infrastructure/emiff/feature
    diagnostics_topic: /diagnostics
