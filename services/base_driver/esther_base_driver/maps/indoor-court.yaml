# The base driver's map of its hall: the surveyed static surfaces of one indoor hard court's hall,
# for map-based LiDAR localization (map_loc.py) and collision checking. Loaded by path from the
# settings (`lidar.map_file`; default: this packaged file). A lab measures its hall (tape or a
# total station: walls, fences, the net line, the posts and the fixed furniture, to ~1 cm) and
# writes the result here; this one is the indoor court the simulated world scans (a test checks
# that both hold the same geometry).
#
# Format: `esther-hall-map` version 1. World frame: origin at the centre mark of the robot's
# baseline, x toward the net, y to the robot's left, z up; metres.
#   panels:    vertical surfaces over the floor segment a -> b ([x, y]); `bottom_m`, `top_m` are
#              [at a, at b] heights; `hit_probability`: the share of beams a surface returns.
#   cylinders: vertical posts (`centre`, `radius_m`, `bottom_m`, `top_m`).
#   boxes:     axis-aligned boxes (`min`, `max` corners [x, y, z]).
# In the floor plane a panel is a segment, a box its rectangle's sides, a cylinder a circle.
format: esther-hall-map
version: 1
name: indoor-court
floor_z_m: 0.0
panels:
  # The hall: ITF run-back 6.40 m behind each baseline, side-run 3.66 m beyond the doubles lines.
  - {name: back_wall, kind: wall, a: [-6.40, -9.145], b: [-6.40, 9.145], bottom_m: [0.0, 0.0], top_m: [8.0, 8.0], hit_probability: 1.0}
  - {name: far_wall, kind: wall, a: [30.17, -9.145], b: [30.17, 9.145], bottom_m: [0.0, 0.0], top_m: [8.0, 8.0], hit_probability: 1.0}
  - {name: left_wall, kind: wall, a: [-6.40, 9.145], b: [30.17, 9.145], bottom_m: [0.0, 0.0], top_m: [8.0, 8.0], hit_probability: 1.0}
  # The next court is to the right: a divider curtain of netting hangs between them, and behind it
  # the far side wall of the next court.
  - {name: right_divider_curtain, kind: fence, a: [-6.40, -9.145], b: [30.17, -9.145], bottom_m: [0.0, 0.0], top_m: [3.0, 3.0], hit_probability: 0.6}
  - {name: next_court_wall, kind: wall, a: [-6.40, -27.43], b: [30.17, -27.43], bottom_m: [0.0, 0.0], top_m: [8.0, 8.0], hit_probability: 1.0}
  # A low spectator barrier behind the robot's baseline (1 m high, leaves room along the walls).
  - {name: back_barrier, kind: fence, a: [-4.50, -6.0], b: [-4.50, 6.0], bottom_m: [0.0, 0.0], top_m: [1.0, 1.0], hit_probability: 1.0}
  # The net: 1.07 m at the posts, 0.914 m at the centre strap; mesh, so about half the beams pass.
  - {name: net_right, kind: net, a: [11.885, -6.399], b: [11.885, 0.0], bottom_m: [0.0, 0.0], top_m: [1.07, 0.914], hit_probability: 0.5}
  - {name: net_left, kind: net, a: [11.885, 0.0], b: [11.885, 6.399], bottom_m: [0.0, 0.0], top_m: [0.914, 1.07], hit_probability: 0.5}
cylinders:
  # Posts 0.914 m outside the doubles sidelines (ITF), 1.07 m high.
  - {name: net_post_right, kind: post, centre: [11.885, -6.399], radius_m: 0.05, bottom_m: 0.0, top_m: 1.07}
  - {name: net_post_left, kind: post, centre: [11.885, 6.399], radius_m: 0.05, bottom_m: 0.0, top_m: 1.07}
boxes:
  - {name: umpire_chair, kind: furniture, min: [11.4, 7.0, 0.0], max: [12.4, 7.8, 2.0]}
  - {name: players_bench, kind: furniture, min: [9.5, 7.6, 0.0], max: [11.0, 8.1, 0.5]}
