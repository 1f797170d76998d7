# court-8m: the paper's court trials with the ball launcher 7.9 m from the interception plane
# (Table I, row 1; and the 50-launch histogram: time to the plane 1.71-2.26 s, mode ~1.9 s; height
# at the plane mean ~1.36 m, std ~0.13 m). Copy this file and change it; load it with
# `--scenario path/to/file.yaml`. Units are in the field names; angles in degrees here.
name: court-8m
description: Indoor hard court, ball launcher on the robot's side of the net 7.9 m from the hitting plane.
venue: court            # court (net, lines, indoor hall) or lab (11 m x 4.57 m, no lines)
surface: indoor_hard    # indoor_hard, lab_floor or concrete (bounce.py)
plane_x_m: 0.0          # the hitting plane through the robot's centre (the robot starts at the origin)
ball_variation: true    # each ball's mass, diameter and drag drawn within the ITF ranges
air:
  density_kg_m3: 1.225
  wind_mps: [0.0, 0.0, 0.0]   # indoors
feeder:
  kind: launcher
  position_m:           # release point of the launcher's wheels
    x: {mean: 7.9, std: 0.0}
    y: {mean: 0.0, std: 0.0}
    z: {mean: 1.35, std: 0.0}
  speed_mps: {mean: 8.01, std: 0.18}           # Table I: 8.01 m/s on average
  elevation_deg: {mean: 48.0, std: 1.3}
  azimuth_deg: {mean: 0.0, std: 1.6}           # about the aim at the nominal forehand contact point
  topspin_rps: {mean: 0.0, std: 3.0}
  sidespin_rps: {mean: 0.0, std: 1.0}
  aim_height_m: 1.36    # the aim's height, which sets its lateral offset y_c(z) (reach.py)
  interval_s: 6.0
reference:              # REFERENCE.md, what `esther bench feeder` compares with
  distance_m: 7.9
  launch_speed_mps: 8.01
  lateral_iqr_m: 0.31
  lateral_std_m: 0.23
  height_mean_m: 1.36
  height_std_m: 0.13
  time_min_s: 1.71
  time_max_s: 2.26
  time_mode_s: 1.9
  share_needing_move: 0.65
  hit_rate: 0.73
  success_rate: 0.66
