# lab-human: the paper's lab trials with a person feeding 7.5 m from the interception plane (Table
# I, row 4: 6.56 m/s; lateral IQR 0.54 m, std 0.52 m). A person feeds with a racket: the release
# point, speed, elevation and topspin vary from ball to ball and the direction has heavy tails
# (Student-t azimuth). Success in the lab: the return crosses the feeder's plane above 1.07 m.
name: lab-human
description: Lab (11 m x 4.57 m, no lines), a person feeding with a racket 7.5 m from the hitting plane.
venue: lab            # court (net, lines, indoor hall) or lab (11 m x 4.57 m, no lines)
surface: lab_floor    # indoor_hard, lab_floor or concrete (bounce.py)
plane_x_m: 0.0          # the hitting plane through the robot's centre (the robot starts at the origin)
return_target_m: [7.5, 0.0, 1.6]  # returns aimed at the feeder, crossing its plane at 1.6 m (success: above 1.07 m; the ceiling is at 4 m)
ball_variation: true    # each ball's mass, diameter and drag drawn within the ITF ranges
air:
  density_kg_m3: 1.225
  wind_mps: [0.0, 0.0, 0.0]   # indoors
feeder:
  kind: human
  position_m:           # release point
    x: {mean: 7.5, std: 0.15}
    y: {mean: 0.0, std: 0.15}
    z: {mean: 1.2, std: 0.08}
  speed_mps: {mean: 6.56, std: 0.4}           # Table I: 6.56 m/s on average
  elevation_deg: {mean: 50.0, std: 2.5}
  azimuth_deg: {mean: 0.0, std: 4.6, dof: 4.0}      # about the aim at the nominal forehand contact point
  topspin_rps: {mean: 37.0, std: 5.0, min: 0.0}
  sidespin_rps: {mean: 0.0, std: 3.0}
  aim_height_m: 1.36    # the aim's height, which sets its lateral offset y_c(z) (reach.py)
  interval_s: 6.0
reference:              # REFERENCE.md (Table I), what `esther bench feeder` compares with
  distance_m: 7.5
  launch_speed_mps: 6.56
  lateral_iqr_m: 0.54
  lateral_std_m: 0.52
  hit_rate: 0.40
  success_rate: 0.33
