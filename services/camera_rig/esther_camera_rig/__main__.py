"""``python -m esther_camera_rig --config rig1.yaml``."""

from esther_camera_rig.node import CameraRigNode
from esther_shared.runtime import main

raise SystemExit(main(CameraRigNode))
