# Written by `esther deploy sim-configs`; tests/deploy checks it matches the match's plan.
bus:
  connect:
  - tcp/127.0.0.1:7447
  robot: esther
fusion_lag_ms: 120.0
initial_x: 0.0
initial_y: 0.0
initial_yaw: 1.5707963267948966
lidar:
  enabled: true
link:
  board_lag_ms: 100.0
  rc_switch: autonomous
  type: sim
link_timeout_ms: 250.0
