# Written by `esther deploy sim-configs`; tests/deploy checks it matches the match's plan.
backend:
  setpoint_lead_ms: 40.0
  type: sim
bus:
  connect:
  - tcp/127.0.0.1:7447
  robot: esther
feedback_timeout_ms: 250.0
max_command_delay_ms: 120.0
max_tracking_lag_ms: 100.0
rate_hz: 125.0
