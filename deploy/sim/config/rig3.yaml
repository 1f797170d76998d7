# Written by `esther deploy sim-configs`; tests/deploy checks it matches the match's plan.
bus:
  connect:
  - tcp/127.0.0.1:7447
  robot: esther
camera:
  fps: 25.0
  layout: court
  resolution: HD
  type: sim
instance: rig3
seed: 0
