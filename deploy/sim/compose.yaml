# The whole simulated match in containers: a router, the world and every service, one container
# per rig. Build the image first (see deploy/README.md):
#   ./dev wheelhouse && docker build -f deploy/Dockerfile -t esther:local \
#     --build-arg PACKAGES="esther-sim esther-camera-rig esther-fusion esther-strategizer esther-base-driver esther-arm-driver" .
#   docker compose -f deploy/sim/compose.yaml up -d
# Settings: deploy/sim/config/*.yaml (written by `esther deploy sim-configs`).
# Only host networking exists on the CI machine's Docker engine (ENVIRONMENT.md); every service is a
# zenoh client of the router on 127.0.0.1:7447.
name: esther-sim

x-service: &service
  image: ${ESTHER_IMAGE:-esther:local}
  network_mode: host
  restart: "no"
  volumes:
    - ./config:/config:ro
  depends_on:
    router:
      condition: service_healthy
  # Each health check is a Python process that opens a zenoh session (~0.4 s of CPU): twelve
  # containers checked every 10 s (the image's default) took a fifth of this 2-core machine. The
  # router keeps 10 s, since every other container waits for it to be healthy.
  healthcheck:
    interval: 30s

services:
  router:
    image: ${ESTHER_IMAGE:-esther:local}
    network_mode: host
    environment:
      ESTHER_SERVICE: router
      ESTHER_INSTANCE: "0"
      ESTHER_CONNECT: tcp/127.0.0.1:7447
    command: ["python", "-m", "esther_shared.probe", "router", "--listen", "tcp/127.0.0.1:7447"]

  sim:
    <<: *service
    environment:
      ESTHER_SERVICE: sim
      ESTHER_INSTANCE: "0"
      ESTHER_CONNECT: tcp/127.0.0.1:7447
    command: ["python", "-m", "esther_sim", "--config", "/config/sim.yaml"]

  rig1:
    <<: *service
    environment:
      ESTHER_SERVICE: camera_rig
      ESTHER_INSTANCE: "rig1"
      ESTHER_CONNECT: tcp/127.0.0.1:7447
    command: ["python", "-m", "esther_camera_rig", "--config", "/config/rig1.yaml"]

  rig2:
    <<: *service
    environment:
      ESTHER_SERVICE: camera_rig
      ESTHER_INSTANCE: "rig2"
      ESTHER_CONNECT: tcp/127.0.0.1:7447
    command: ["python", "-m", "esther_camera_rig", "--config", "/config/rig2.yaml"]

  rig3:
    <<: *service
    environment:
      ESTHER_SERVICE: camera_rig
      ESTHER_INSTANCE: "rig3"
      ESTHER_CONNECT: tcp/127.0.0.1:7447
    command: ["python", "-m", "esther_camera_rig", "--config", "/config/rig3.yaml"]

  rig4:
    <<: *service
    environment:
      ESTHER_SERVICE: camera_rig
      ESTHER_INSTANCE: "rig4"
      ESTHER_CONNECT: tcp/127.0.0.1:7447
    command: ["python", "-m", "esther_camera_rig", "--config", "/config/rig4.yaml"]

  rig5:
    <<: *service
    environment:
      ESTHER_SERVICE: camera_rig
      ESTHER_INSTANCE: "rig5"
      ESTHER_CONNECT: tcp/127.0.0.1:7447
    command: ["python", "-m", "esther_camera_rig", "--config", "/config/rig5.yaml"]

  rig6:
    <<: *service
    environment:
      ESTHER_SERVICE: camera_rig
      ESTHER_INSTANCE: "rig6"
      ESTHER_CONNECT: tcp/127.0.0.1:7447
    command: ["python", "-m", "esther_camera_rig", "--config", "/config/rig6.yaml"]

  fusion:
    <<: *service
    environment:
      ESTHER_SERVICE: fusion
      ESTHER_INSTANCE: "0"
      ESTHER_CONNECT: tcp/127.0.0.1:7447
    command: ["python", "-m", "esther_fusion", "--config", "/config/fusion.yaml"]

  strategizer:
    <<: *service
    environment:
      ESTHER_SERVICE: strategizer
      ESTHER_INSTANCE: "0"
      ESTHER_CONNECT: tcp/127.0.0.1:7447
    command: ["python", "-m", "esther_strategizer", "--config", "/config/strategizer.yaml"]

  base_driver:
    <<: *service
    environment:
      ESTHER_SERVICE: base_driver
      ESTHER_INSTANCE: "0"
      ESTHER_CONNECT: tcp/127.0.0.1:7447
    command: ["python", "-m", "esther_base_driver", "--config", "/config/base_driver.yaml"]

  arm_driver:
    <<: *service
    environment:
      ESTHER_SERVICE: arm_driver
      ESTHER_INSTANCE: "0"
      ESTHER_CONNECT: tcp/127.0.0.1:7447
    command: ["python", "-m", "esther_arm_driver", "--config", "/config/arm_driver.yaml"]
