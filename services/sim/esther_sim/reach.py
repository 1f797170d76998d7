"""The robot's nominal forehand contact and what it reaches without moving the chair.

At contact the FEG stroke has the arm fully extended sideways to the robot's right, so the racket
centre lies on a circle of radius ``SHOULDER_TO_RACKET_CENTRE_M`` about the shoulder in the hitting
plane (through the chair's centre). The WAM's shoulder is its base frame's origin, mounted
``WAM_MOUNT_XYZ`` on the chair (robot.py). A ball at height z is met at the lateral offset

    y_c(z) = chair_y - sqrt(R^2 - (z - z_sh)^2)

(about 1.12 m to the right at 1.36 m). The ball is reachable without moving when it is within half a
racket head of that point and not below the lowest contact height the stroke allows.
"""

from __future__ import annotations

import math

from esther_shared.robot import MIN_CONTACT_HEIGHT_M, RACKET_HEAD_WIDTH_M, WAM_MOUNT_XYZ

# ESTHER's code (REFERENCE.md): shoulder to racket centre at contact.
SHOULDER_TO_RACKET_CENTRE_M = 1.42
SHOULDER_HEIGHT_M = WAM_MOUNT_XYZ[2]
REACH_TOLERANCE_M = RACKET_HEAD_WIDTH_M / 2.0
MIN_HEIGHT_M = MIN_CONTACT_HEIGHT_M
# The ball height the feeders aim for (REFERENCE: mean height at the plane, court launches).
NOMINAL_CONTACT_HEIGHT_M = 1.36


def nominal_contact_y(z: float, chair_y: float = 0.0) -> float:
    """Lateral position (world y) of the racket centre at contact for a ball at height ``z``.

    NaN above the reach of the extended arm (|z - z_sh| > R).
    """
    dz = z - SHOULDER_HEIGHT_M
    rr = SHOULDER_TO_RACKET_CENTRE_M**2 - dz * dz
    if rr < 0.0:
        return math.nan
    return chair_y - math.sqrt(rr)


def lateral_error(y: float, z: float, chair_y: float = 0.0) -> float:
    """How far (m) the chair must move sideways for the nominal contact to meet a ball at (y, z)."""
    yc = nominal_contact_y(z, chair_y)
    return math.inf if math.isnan(yc) else y - yc


def reachable_without_moving(y: float, z: float, chair_y: float = 0.0) -> bool:
    """A ball crossing the hitting plane at (y, z) meets the racket head with the chair where it is."""
    return z >= MIN_HEIGHT_M and abs(lateral_error(y, z, chair_y)) <= REACH_TOLERANCE_M
