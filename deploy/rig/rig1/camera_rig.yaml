# Example settings for one rig's Jetson (copy to deploy/rig/<rig id>/ and edit); fields are documented
# in services/camera_rig/README.md. instance and bus.connect come from the compose file's environment.
camera:
  type: uvc
  device: /dev/video0
  resolution: FHD
  fps: 30
  exposure_ms: 2.0
calibration_file: /rig/SN28100101.conf
extrinsics_file: /rig/extrinsics.yaml
