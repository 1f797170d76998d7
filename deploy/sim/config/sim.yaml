# Written by `esther deploy sim-configs`; tests/deploy checks it matches the match's plan.
arm_feedback_rate_hz: 125.0
bus:
  connect:
  - tcp/127.0.0.1:7447
  robot: esther
first_launch_s: 5.0
first_trial: 1
gap_s: 4.0
launch_seed: 0
model_detections: none
scenario: court-8m
seed: 0
trials: 3
with_lidar: true
