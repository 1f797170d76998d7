# Written by `esther deploy sim-configs`; tests/deploy checks it matches the match's plan.
bus:
  connect:
  - tcp/127.0.0.1:7447
  robot: esther
chair_yaw_rad: 1.5707963267948966
command_lead_ms: 120.0
