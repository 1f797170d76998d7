# The court: what runs on the robot's onboard computer. Each rig's Jetson runs deploy/rig/compose.yaml
# and connects here over Wi-Fi. Build the images from a wheelhouse first (deploy/README.md):
#   ./dev wheelhouse
#   docker compose build
#   docker compose up -d
# Settings live in deploy/court/config/ (copy the examples and edit them for your court).
name: esther-court

x-build: &build
  context: .
  dockerfile: deploy/Dockerfile
  args:
    BASE: ${ESTHER_BASE:-python:3.11-slim}

x-service: &service
  network_mode: host  # rigs reach the router on this computer's Wi-Fi address
  restart: unless-stopped
  volumes:
    - ./deploy/court/config:/config:ro
  depends_on:
    router:
      condition: service_healthy

services:
  router:
    image: esther-router:local
    build:
      <<: *build
      args:
        BASE: ${ESTHER_BASE:-python:3.11-slim}
        PACKAGES: esther-shared
    network_mode: host
    restart: unless-stopped
    environment: {ESTHER_SERVICE: router, ESTHER_INSTANCE: "0", ESTHER_CONNECT: "tcp/127.0.0.1:7447"}
    command: ["python", "-m", "esther_shared.probe", "router", "--listen", "tcp/0.0.0.0:7447"]

  fusion:
    <<: *service
    image: esther-fusion:local
    build:
      <<: *build
      args: {BASE: "${ESTHER_BASE:-python:3.11-slim}", PACKAGES: esther-fusion}
    environment: {ESTHER_SERVICE: fusion, ESTHER_INSTANCE: "0", ESTHER_CONNECT: "tcp/127.0.0.1:7447"}
    command: ["python", "-m", "esther_fusion", "--config", "/config/fusion.yaml"]

  strategizer:
    <<: *service
    image: esther-strategizer:local
    build:
      <<: *build
      args: {BASE: "${ESTHER_BASE:-python:3.11-slim}", PACKAGES: esther-strategizer}
    environment: {ESTHER_SERVICE: strategizer, ESTHER_INSTANCE: "0", ESTHER_CONNECT: "tcp/127.0.0.1:7447"}
    command: ["python", "-m", "esther_strategizer", "--config", "/config/strategizer.yaml"]

  base_driver:
    <<: *service
    image: esther-base-driver:local
    build:
      <<: *build
      args: {BASE: "${ESTHER_BASE:-python:3.11-slim}", PACKAGES: esther-base-driver}
    devices: ["${ESTHER_SERIAL:-/dev/ttyACM0}:/dev/ttyACM0"]
    group_add: [dialout]
    environment: {ESTHER_SERVICE: base_driver, ESTHER_INSTANCE: "0", ESTHER_CONNECT: "tcp/127.0.0.1:7447"}
    command: ["python", "-m", "esther_base_driver", "--config", "/config/base_driver.yaml"]

  arm_driver:
    <<: *service
    image: esther-arm-driver:local
    build:
      <<: *build
      args: {BASE: "${ESTHER_BASE:-python:3.11-slim}", PACKAGES: esther-arm-driver}
    environment: {ESTHER_SERVICE: arm_driver, ESTHER_INSTANCE: "0", ESTHER_CONNECT: "tcp/127.0.0.1:7447"}
    command: ["python", "-m", "esther_arm_driver", "--config", "/config/arm_driver.yaml"]
