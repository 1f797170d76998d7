"""Checks that a sequence of wheel surface speeds respects the chair's limits."""

from __future__ import annotations

from collections.abc import Sequence

from esther_base_driver.planner import Limits

EPS = 1e-6


def violations(wheels: Sequence[tuple[float, float]], lim: Limits, dt: float, start: tuple[float, float] = (0.0, 0.0)
               ) -> list[str]:
    out: list[str] = []
    prev = start
    up, down = lim.accel_mps2 * dt, lim.decel_mps2 * dt
    for k, w in enumerate(wheels):
        for side in (0, 1):
            a, b = prev[side], w[side]
            if abs(b) > lim.speed_mps + EPS:
                out.append(f"tick {k}: wheel {side} speed {b:.4f} > {lim.speed_mps}")
            if a * b < 0.0:  # crossed zero: time to brake to zero plus time to speed up must fit in dt
                used = abs(a) / lim.decel_mps2 + abs(b) / lim.accel_mps2
                if used > dt * (1 + 1e-6) + EPS:
                    out.append(f"tick {k}: wheel {side} reversal {a:.4f}->{b:.4f} too fast")
            elif abs(b) > abs(a):
                if abs(b) - abs(a) > up + EPS:
                    out.append(f"tick {k}: wheel {side} accel {(abs(b) - abs(a)) / dt:.3f} m/s^2")
            elif abs(a) - abs(b) > down + EPS:
                out.append(f"tick {k}: wheel {side} decel {(abs(a) - abs(b)) / dt:.3f} m/s^2")
        if abs(w[1] - w[0]) / lim.track_m > lim.max_yaw_rate_rps + EPS:
            out.append(f"tick {k}: yaw rate {(w[1] - w[0]) / lim.track_m:.3f}")
        prev = w
    return out
