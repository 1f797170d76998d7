# court-12m: the paper's court trials with the ball launcher 12.8 m from the interception plane, just
# beyond the net (Table I, row 2: 12.64 m/s; lateral IQR 0.26 m, std 0.29 m: heavier tails than a
# normal spread, hence a Student-t azimuth). At that speed a flat feed that bounces arrives below the
# arm's lowest contact (0.84 m): this launcher lobs, and the ball reaches the plane on the full,
# falling, at about 1.3 m. Copy this file and change it; load it with `--scenario path/to/file.yaml`.
name: court-12m
description: Indoor hard court, ball launcher beyond the net 12.8 m from the hitting plane, lobbed feed.
venue: court            # court (net, lines, indoor hall) or lab (11 m x 4.57 m, no lines)
surface: indoor_hard    # indoor_hard, lab_floor or concrete (bounce.py)
plane_x_m: 0.0          # the hitting plane through the robot's centre (the robot starts at the origin)
ball_variation: true    # each ball's mass, diameter and drag drawn within the ITF ranges
air:
  density_kg_m3: 1.225
  wind_mps: [0.0, 0.0, 0.0]   # indoors
feeder:
  kind: launcher
  position_m:           # release point
    x: {mean: 12.8, std: 0.0}
    y: {mean: 0.0, std: 0.0}
    z: {mean: 1.3, std: 0.0}
  speed_mps: {mean: 12.64, std: 0.25}           # Table I: 12.64 m/s on average
  elevation_deg: {mean: 36.0, std: 0.6}
  azimuth_deg: {mean: 0.0, std: 1.4, dof: 3.0}      # about the aim at the nominal forehand contact point
  topspin_rps: {mean: 0.0, std: 3.0}
  sidespin_rps: {mean: 0.0, std: 1.0}
  aim_height_m: 1.36    # the aim's height, which sets its lateral offset y_c(z) (reach.py)
  interval_s: 6.0
reference:              # REFERENCE.md (Table I), what `esther bench feeder` compares with
  distance_m: 12.8
  launch_speed_mps: 12.64
  lateral_iqr_m: 0.26
  lateral_std_m: 0.29
  hit_rate: 0.60
  success_rate: 0.53
