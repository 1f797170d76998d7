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
imu:
  source:
    type: zed2  # the ZED2's sensor module over USB HID (hidraw), read without the ZED SDK
    # unset: the first /sys/class/hidraw device with Stereolabs' vendor id (2b03) and a ZED2/ZED2i
    # sensor product id (f781/f881); a udev symlink (e.g. /dev/zed2-imu) is steadier
    # device_path: /dev/zed2-imu
    # the base's x, y, z as the IMU's signed axes; check on the chair (standing: +g on z)
    mount_axes: ["+x", "+y", "+z"]
