"""The project's default topic names, in one place (docs/architecture.md#topics-frames-and-stamps). Every node
takes them as parameter defaults and every one can be remapped (`--ros-args -r OLD:=NEW`)."""

VEHICLE_IMAGE = "/vehicle/camera/image/compressed"
VEHICLE_INFO = "/vehicle/camera/camera_info"
VEHICLE_CAM_POSE = "/vehicle/camera/pose"
VEHICLE_POSE = "/vehicle/pose"
INFRA_IMAGE = "/infrastructure/camera/image/compressed"
INFRA_INFO = "/infrastructure/camera/camera_info"
INFRA_CAM_POSE = "/infrastructure/camera/pose"
GT_BOXES = "/ground_truth/boxes"
CLOCK = "/clock"
FEATURE = "/infrastructure/emiff/feature"
DETECTIONS = "/vehicle/emiff/detections"
DIAGNOSTICS = "/diagnostics"
INFRA_DIAGNOSTICS = "/infrastructure/diagnostics"   # `emiff link`: the infra node's /diagnostics, remapped on its host


def relative(topic: str) -> str:
    """The name a node uses: relative (it takes the node's namespace), except /diagnostics, which stays absolute."""
    return topic if topic == DIAGNOSTICS else topic.lstrip("/")
