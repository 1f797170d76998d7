"""The simulated arm plant: tracking with lag, saturation, hard stops, determinism."""

from __future__ import annotations

import numpy as np
import pytest

from esther_shared import wam
from esther_sim.arm import ArmPlant, ArmPlantParams


def _stream(plant: ArmPlant, knots: wam.Knots, t0: float, rate_hz: float = 500.0) -> list[tuple[float, float]]:
    """Stream the trajectory's setpoints at the controller rate; return (t, error of base yaw)."""
    errs = []
    n = int(knots.duration * rate_hz) + 50
    for i in range(n):
        t = t0 + i / rate_hz
        q, qd, qdd = knots.evaluate(t - t0)
        plant.set_reference(t, q, qd, qdd)
        plant.advance_to(t + 1.0 / rate_hz)
        q_ref, _, _ = knots.evaluate(plant.t - t0)
        errs.append((plant.t, float(np.max(np.abs(plant.q - q_ref)))))
    return errs


def _swing() -> wam.Knots:
    """Base yaw from rest to 3.9 rad/s and back at 6.82 rad/s^2 (the FEG's triangle)."""
    a, v = 6.82, 3.9
    T = v / a
    z = np.zeros(7)
    q0 = np.array([-1.1, 0.9, -1.57, 0.0, -0.9, 0.0, 0.0])
    q1 = q0.copy()
    q1[0] += 0.5 * v * T
    q2 = q1.copy()
    q2[0] += 0.5 * v * T
    v1 = z.copy()
    v1[0] = v
    a0 = z.copy()
    a0[0] = a
    return wam.Knots(np.array([0.0, T, 2 * T]), np.stack([q0, q1, q2]), np.stack([z, v1, z]), np.stack([a0, -a0, z]))


def test_tracks_a_streamed_swing_within_a_millimetre_at_the_racket() -> None:
    k = _swing()
    plant = ArmPlant.at_rest(k.q[0], t=10.0)
    errs = _stream(plant, k, 10.0)
    worst = max(e for _, e in errs)
    # The arm is 1.2 m long: 1e-3 rad is ~1.2 mm at the racket.
    assert worst < 1e-3
    assert worst > 1e-7  # the torque lag is really there


def test_step_response_lags_and_settles() -> None:
    plant = ArmPlant.at_rest(np.zeros(7))
    target = np.zeros(7)
    target[1] = 0.2
    plant.set_reference(0.0, target, np.zeros(7), np.zeros(7))
    plant.advance_to(0.01)
    assert 0.0 < plant.q[1] < 0.1  # lagging after 10 ms
    plant.advance_to(0.5)
    assert plant.q[1] == pytest.approx(0.2, abs=1e-4)


def test_saturates_and_stops_on_hard_stops() -> None:
    params = ArmPlantParams()
    plant = ArmPlant.at_rest(np.zeros(7), params=params)
    target = np.zeros(7)
    target[0] = 10.0  # far beyond the base-yaw stop
    plant.set_reference(0.0, target, np.zeros(7), np.zeros(7))
    peak_v = 0.0
    peak_a = 0.0
    prev = plant.qd.copy()
    for _ in range(4000):
        plant.step(0.0005)
        peak_v = max(peak_v, abs(plant.qd[0]))
        peak_a = max(peak_a, abs(plant.qd[0] - prev[0]) / 0.0005)
        prev = plant.qd.copy()
    assert peak_v <= params.v_cap[0] + 1e-9
    assert plant.q[0] == pytest.approx(params.q_stop_max[0])
    assert plant.at_stop[0]


def test_deterministic_and_racket_face_from_kinematics() -> None:
    k = _swing()
    a, b = ArmPlant.at_rest(k.q[0]), ArmPlant.at_rest(k.q[0])
    _stream(a, k, 0.0)
    _stream(b, k, 0.0)
    assert np.array_equal(a.q, b.q)
    chair = (0.0, 1.0, np.pi / 2)
    np.testing.assert_allclose(a.racket_face(chair).centre, wam.racket_face(a.q, chair).centre)
    np.testing.assert_allclose(a.racket_velocity(chair), wam.racket_velocity(a.q, a.qd, chair))


def test_setpoints_streamed_ahead_of_a_slow_bus_are_applied_at_their_stamps() -> None:
    """The driver streams each setpoint 60 ms ahead; the bus delivers them in order 20-50 ms late.
    Applied at their stamps, the plant follows the swing as closely as with an instant bus; the same
    setpoints applied as they arrive (no lead) leave it behind by tenths of a radian."""
    k = _swing()
    rng = np.random.default_rng(0)

    def run(lead_s: float) -> float:
        plant = ArmPlant.at_rest(k.q[0], t=10.0 - lead_s)  # the swing starts at 10 s
        sent = []
        arrival = 0.0
        for i in range(int(k.duration * 500) + 100):
            t = 10.0 - lead_s + i / 500
            q, qd, qdd = k.evaluate(t + lead_s - 10.0)
            arrival = max(arrival, t + float(rng.uniform(0.02, 0.05)))  # one stream: in order, in bursts
            sent.append((arrival, t + lead_s, q, qd, qdd))
        worst = 0.0
        for arrival, stamp, q, qd, qdd in sent:
            plant.advance_to(arrival)
            q_ref, _, _ = k.evaluate(max(plant.t - 10.0, 0.0))
            worst = max(worst, float(np.max(np.abs(plant.q - q_ref))))
            plant.set_reference(stamp, q, qd, qdd)
        return worst

    assert run(0.06) < 1e-3
    assert run(0.0) > 0.05


def test_a_repeated_hold_queues_nothing() -> None:
    plant = ArmPlant.at_rest(np.zeros(7), t=0.0)
    for i in range(50):
        plant.set_reference(0.06 + i * 0.002, np.zeros(7), np.zeros(7), np.zeros(7))
    assert not plant.ahead
    moved = np.full(7, 0.1)
    plant.set_reference(0.2, moved, np.zeros(7), np.zeros(7))
    assert len(plant.ahead) == 1
    plant.advance_to(0.19)
    assert np.allclose(plant.q, 0.0)
    plant.advance_to(0.6)
    assert np.allclose(plant.q, moved, atol=1e-3)
