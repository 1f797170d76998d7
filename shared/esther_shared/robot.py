"""The robot's description: facts about the hardware that every service may rely on.

Sources: ../shared/REFERENCE.md (paper and the original code) and ENVIRONMENT.md (libbarrett's
WAM DH table). These are measured facts of the machine, not models of the world's physics.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

# --- Barrett WAM 7-DoF, standard DH (libbarrett wam7w.conf): alpha, a, d per joint (theta = q)
WAM_DH: tuple[tuple[float, float, float], ...] = (
    (-np.pi / 2, 0.0, 0.0),
    (np.pi / 2, 0.0, 0.0),
    (-np.pi / 2, 0.045, 0.55),
    (np.pi / 2, -0.045, 0.0),
    (-np.pi / 2, 0.0, 0.30),
    (np.pi / 2, 0.0, 0.0),
    (0.0, 0.0, 0.0609),
)
JOINT_NAMES = ("base_yaw", "shoulder_pitch", "shoulder_yaw", "elbow", "wrist_yaw", "wrist_pitch", "palm_yaw")


@dataclass(frozen=True)
class JointLimits:
    q_min: tuple[float, ...]
    q_max: tuple[float, ...]
    v_max: tuple[float, ...]
    a_max: tuple[float, ...]

    def arrays(self) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        return (np.array(self.q_min), np.array(self.q_max), np.array(self.v_max), np.array(self.a_max))


# The original code's limits (REFERENCE.md): tighter than the DH table's, and what the stroke uses.
WAM_LIMITS = JointLimits(
    q_min=(-2.6, -1.98, -2.8, -0.9, -4.65, -1.57, -2.95),
    q_max=(2.6, 1.98, 2.8, 3.1, 1.35, 1.57, 2.95),
    v_max=(3.9, 6.3, 10.0, 10.0, 24.0, 19.0, 27.0),
    a_max=(6.82, 11.5, 17.0, 21.5, 84.0, 110.0, 100.0),
)

# Mount on the chair (ENVIRONMENT.md): WAM base 0.49 m above the chair's base-link ground plane,
# offset (0.0794, 0, 0.001) with yaw pi. Racket: 0.07 m past the palm, hitting point 0.52 m further.
WAM_MOUNT_XYZ = (0.0794, 0.0, 0.49 + 0.001)
WAM_MOUNT_YAW = float(np.pi)
RACKET_HANDLE_M = 0.07
RACKET_CENTRE_M = 0.07 + 0.52
# A tennis racket head: ~0.32 m long, ~0.25 m wide (ITF maximum 39.4 x 29.2 cm for the strung face).
RACKET_HEAD_LENGTH_M = 0.32
RACKET_HEAD_WIDTH_M = 0.25
# Original code: the contact height must be at least 0.839 m.
MIN_CONTACT_HEIGHT_M = 0.839


# --- Wheelchair (REFERENCE.md)
@dataclass(frozen=True)
class ChairSpec:
    wheel_radius_m: float = 0.3225
    track_m: float = 0.92
    gear_ratio: float = 20.0
    encoder_cpr: int = 8192  # at the motor
    encoder_rate_hz: float = 250.0
    imu_rate_hz: float = 400.0
    lidar_rate_hz: float = 20.0
    # Measured in autonomous mode (paper).
    accel_mps2: float = 1.42
    decel_mps2: float = 1.60
    # Manual mode maxima (paper): 4.34 m/s, 5.8 rad/s.
    v_max_mps: float = 4.34
    omega_max_rps: float = 5.8
    mass_kg: float = 86.0


CHAIR = ChairSpec()

# --- RC receiver pulse widths for the mode switch are defined by the base driver's firmware.
