# lab-launcher: the paper's lab trials with the ball launcher 7.5 m from the interception plane
# (Table I, row 3: 6.79 m/s; lateral IQR 0.28 m, std 0.20 m). The lab floor grips (ESTHER's
# multipliers 0.37 along, 0.60 across, 0.70 vertical): a flat ball fed at 6.79 m/s bounces twice and arrives
# far too low, so this launcher puts topspin on (35 rev/s), which the floor turns into forward
# speed. Success in the lab: the return crosses the feeder's plane above 1.07 m.
name: lab-launcher
description: Lab (11 m x 4.57 m, no lines), ball launcher 7.5 m from the hitting plane, topspin.
venue: lab            # court (net, lines, indoor hall) or lab (11 m x 4.57 m, no lines)
surface: lab_floor    # indoor_hard, lab_floor or concrete (bounce.py)
plane_x_m: 0.0          # the hitting plane through the robot's centre (the robot starts at the origin)
return_target_m: [7.5, 0.0, 1.6]  # returns aimed at the feeder, crossing its plane at 1.6 m (success: above 1.07 m; the ceiling is at 4 m)
ball_variation: true    # each ball's mass, diameter and drag drawn within the ITF ranges
air:
  density_kg_m3: 1.225
  wind_mps: [0.0, 0.0, 0.0]   # indoors
feeder:
  kind: launcher
  position_m:           # release point
    x: {mean: 7.5, std: 0.0}
    y: {mean: 0.0, std: 0.0}
    z: {mean: 1.3, std: 0.0}
  speed_mps: {mean: 6.79, std: 0.15}           # Table I: 6.79 m/s on average
  elevation_deg: {mean: 50.0, std: 1.0}
  azimuth_deg: {mean: 0.0, std: 1.6}      # about the aim at the nominal forehand contact point
  topspin_rps: {mean: 35.0, std: 2.0}
  sidespin_rps: {mean: 0.0, std: 1.0}
  aim_height_m: 1.36    # the aim's height, which sets its lateral offset y_c(z) (reach.py)
  interval_s: 6.0
reference:              # REFERENCE.md (Table I), what `esther bench feeder` compares with
  distance_m: 7.5
  launch_speed_mps: 6.79
  lateral_iqr_m: 0.28
  lateral_std_m: 0.20
  hit_rate: 0.93
  success_rate: 0.80
