# Six ZED2 rigs on 4 m tripods around ESTHER's indoor court (world frame: origin at the centre mark of
# the robot's baseline, x toward the net, y to the robot's left, z up). Two behind the robot's baseline,
# two beside its half, two beside the net looking along the ball's path from the far side; all inside
# the hall of maps/indoor-court.yaml, the two at the back behind the spectator barrier.
# position: the left camera's optical centre; look_at: a point on its optical axis; roll_deg about it.
# left/right: each eye's factory calibration at FHD (1920x1080) in pixels, radial-tangential distortion;
# the 2K/HD/VGA modes follow from the sensor's crops and binning (esther_sim.render.EyeIntrinsics.at).
# Stereo: as in a ZED SN<serial>.conf, R = Rodrigues(stereo_rotation_rad) maps left-camera coordinates
# to right-camera ones and T = -(baseline, ty, tz).
description: ESTHER indoor court, six rigs
calibration_box: calibration_box.yaml
rigs:
  - id: rig1
    serial: 28100101
    position: [-5.2, -6.5, 4.0]
    look_at: [5.0, 0.0, 0.8]
    roll_deg: 0.62
    left: {fx: 1058.13, fy: 1059.54, cx: 968.25, cy: 536.77, k1: -0.03929, k2: 0.00802, p1: -0.00024, p2: -0.000226, k3: -0.004893}
    right: {fx: 1063.15, fy: 1063.8, cx: 955.23, cy: 535.19, k1: -0.03522, k2: 0.00706, p1: -0.00029, p2: -8.2e-05, k3: -0.004254}
    baseline_mm: 120.091
    ty_mm: -0.03
    tz_mm: 0.2828
    stereo_rotation_rad: [0.001202, 0.006127, 6e-06]
    exposure_ms: 4.0
    lighting: {gain: 0.966, gradient: [0.037, -0.01], vignetting: 0.05, white_balance: [1.018, 1.0, 1.004]}
    noise: {read_noise_dn: 1.2, electrons_per_dn: 25.0}
  - id: rig2
    serial: 28100118
    position: [-5.2, 6.5, 4.0]
    look_at: [5.0, 0.0, 0.8]
    roll_deg: -1.24
    left: {fx: 1063.86, fy: 1064.27, cx: 968.22, cy: 541.46, k1: -0.04431, k2: 0.01191, p1: -1.2e-05, p2: -0.000178, k3: -0.004236}
    right: {fx: 1060.52, fy: 1061.7, cx: 968.93, cy: 545.71, k1: -0.03783, k2: 0.00945, p1: -0.000266, p2: -1.5e-05, k3: -0.00368}
    baseline_mm: 120.146
    ty_mm: 0.0375
    tz_mm: 0.0452
    stereo_rotation_rad: [-0.000557, 0.005276, 0.000626]
    exposure_ms: 4.0
    lighting: {gain: 0.973, gradient: [0.018, -0.035], vignetting: 0.05, white_balance: [0.991, 1.0, 1.019]}
    noise: {read_noise_dn: 1.2, electrons_per_dn: 25.0}
  - id: rig3
    serial: 28100135
    position: [4.0, -8.5, 4.0]
    look_at: [6.0, 0.0, 0.8]
    roll_deg: 0.46
    left: {fx: 1054.32, fy: 1053.86, cx: 963.52, cy: 531.37, k1: -0.04321, k2: 0.01097, p1: -0.000299, p2: -0.000214, k3: -0.005099}
    right: {fx: 1062.28, fy: 1061.53, cx: 971.7, cy: 543.61, k1: -0.04076, k2: 0.01034, p1: 0.000116, p2: -0.000247, k3: -0.004041}
    baseline_mm: 120.124
    ty_mm: 0.027
    tz_mm: -0.2297
    stereo_rotation_rad: [-0.001297, 0.007563, -2.1e-05]
    exposure_ms: 5.0
    lighting: {gain: 1.037, gradient: [0.006, 0.013], vignetting: 0.05, white_balance: [0.972, 1.0, 1.022]}
    noise: {read_noise_dn: 1.2, electrons_per_dn: 25.0}
  - id: rig4
    serial: 28100152
    position: [4.0, 8.5, 4.0]
    look_at: [6.0, 0.0, 0.8]
    roll_deg: 0.48
    left: {fx: 1061.4, fy: 1060.5, cx: 968.64, cy: 534.48, k1: -0.03654, k2: 0.00642, p1: -0.000139, p2: -0.000193, k3: -0.005084}
    right: {fx: 1061.6, fy: 1060.23, cx: 949.16, cy: 547.31, k1: -0.04098, k2: 0.01022, p1: 5.4e-05, p2: -0.0001, k3: -0.004101}
    baseline_mm: 119.761
    ty_mm: 0.0356
    tz_mm: 0.0515
    stereo_rotation_rad: [3.7e-05, 0.005111, -0.00092]
    exposure_ms: 5.0
    lighting: {gain: 1.001, gradient: [-0.011, -0.023], vignetting: 0.05, white_balance: [0.979, 1.0, 1.002]}
    noise: {read_noise_dn: 1.2, electrons_per_dn: 25.0}
  - id: rig5
    serial: 28100169
    position: [12.5, -8.5, 4.0]
    look_at: [14.0, 0.0, 0.8]
    roll_deg: -0.31
    left: {fx: 1053.29, fy: 1052.48, cx: 951.3, cy: 535.03, k1: -0.03842, k2: 0.01121, p1: 2.9e-05, p2: 5.5e-05, k3: -0.005404}
    right: {fx: 1061.54, fy: 1062.1, cx: 968.88, cy: 538.67, k1: -0.0368, k2: 0.01021, p1: -0.000235, p2: 4.6e-05, k3: -0.00542}
    baseline_mm: 120.034
    ty_mm: 0.0359
    tz_mm: 0.1935
    stereo_rotation_rad: [0.001268, 0.004536, 0.00014]
    exposure_ms: 4.5
    lighting: {gain: 1.018, gradient: [0.015, 0.001], vignetting: 0.05, white_balance: [1.007, 1.0, 1.009]}
    noise: {read_noise_dn: 1.2, electrons_per_dn: 25.0}
  - id: rig6
    serial: 28100186
    position: [12.5, 8.5, 4.0]
    look_at: [9.0, 0.0, 0.8]
    roll_deg: -0.02
    left: {fx: 1052.55, fy: 1052.56, cx: 950.03, cy: 547.5, k1: -0.0405, k2: 0.00707, p1: 0.000225, p2: -0.000243, k3: -0.005417}
    right: {fx: 1063.97, fy: 1062.55, cx: 956.58, cy: 539.89, k1: -0.03972, k2: 0.00968, p1: 0.00026, p2: -6e-05, k3: -0.003575}
    baseline_mm: 120.079
    ty_mm: -0.0204
    tz_mm: -0.2139
    stereo_rotation_rad: [0.000206, 0.005244, 0.000313]
    exposure_ms: 4.5
    lighting: {gain: 1.021, gradient: [0.001, 0.017], vignetting: 0.05, white_balance: [0.996, 1.0, 1.029]}
    noise: {read_noise_dn: 1.2, electrons_per_dn: 25.0}
