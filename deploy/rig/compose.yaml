# One camera rig, on its Jetson:
#   RIG_ID=rig3 ESTHER_ROUTER=tcp/192.168.1.10:7447 docker compose -f deploy/rig/compose.yaml up -d
# The rig's settings, ZED factory calibration (SN<serial>.conf) and extrinsics (written by
# `esther calibrate rig`) live in deploy/rig/${RIG_ID}/ on the Jetson.
name: esther-${RIG_ID:?set RIG_ID, e.g. rig3}

services:
  camera_rig:
    image: esther-camera-rig:local
    build:
      context: ../..
      dockerfile: deploy/Dockerfile
      args:
        BASE: ${ESTHER_BASE:-python:3.11-slim}
        PACKAGES: esther-camera-rig
    network_mode: host
    restart: unless-stopped
    devices: ["${ESTHER_CAMERA:-/dev/video0}:/dev/video0"]
    group_add: [video]
    volumes:
      - ./${RIG_ID}:/rig:ro
    environment:
      ESTHER_SERVICE: camera_rig
      ESTHER_INSTANCE: ${RIG_ID}
      ESTHER_CONNECT: ${ESTHER_ROUTER:?set ESTHER_ROUTER to the onboard router, e.g. tcp/192.168.1.10:7447}
    command: ["sh", "-c", "exec python -m esther_camera_rig --config /rig/camera_rig.yaml --set instance=$$ESTHER_INSTANCE --set \"bus.connect=[$$ESTHER_CONNECT]\""]
