# Example settings for the court; every field is documented in services/base_driver/README.md.
bus:
  connect: [tcp/127.0.0.1:7447]
link:
  type: serial
  port: /dev/ttyACM0
  baudrate: 500000
lidar:
  source:
    type: velodyne  # the Puck's UDP data packets, on its factory data port
    host: 0.0.0.0
    port: 2368
