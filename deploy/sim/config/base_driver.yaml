# Written by `esther deploy sim-configs`; tests/deploy checks it matches the match's plan.
bus:
  connect:
  - tcp/127.0.0.1:7447
  robot: esther
initial_x: 0.0
initial_y: 0.0
initial_yaw: 1.5707963267948966
lidar:
  enabled: true
link:
  rc_switch: autonomous
  type: sim
