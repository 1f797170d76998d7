"""Court geometry in the world frame (ITF): origin at the centre mark of the robot's baseline,
x toward the net, y to the robot's left, z up."""

from __future__ import annotations

COURT_LENGTH_M = 23.77
NET_X_M = COURT_LENGTH_M / 2.0  # 11.885
SINGLES_HALF_WIDTH_M = 8.23 / 2.0
DOUBLES_HALF_WIDTH_M = 10.97 / 2.0
SERVICE_LINE_FROM_NET_M = 6.40
NET_HEIGHT_CENTRE_M = 0.914
NET_HEIGHT_POST_M = 1.07
NET_POST_Y_M = DOUBLES_HALF_WIDTH_M + 0.914  # posts stand 0.914 m outside the doubles line
FAR_BASELINE_X_M = COURT_LENGTH_M

# Ball (ITF): mass 56.0-59.4 g, diameter 6.541-6.858 cm.
BALL_RADIUS_M = 0.0335
BALL_MASS_KG = 0.0575
GRAVITY_MPS2 = 9.81
