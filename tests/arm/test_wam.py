"""WAM kinematics against an independent library (Pinocchio) and against finite differences."""

from __future__ import annotations

from typing import Any

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from esther_shared import wam
from esther_shared.robot import RACKET_CENTRE_M, WAM_DH, WAM_LIMITS, WAM_MOUNT_XYZ

pin = pytest.importorskip("pinocchio")

Q = st.tuples(*(st.floats(lo, hi) for lo, hi in zip(WAM_LIMITS.q_min, WAM_LIMITS.q_max, strict=True)))


def _fixed(alpha: float, a: float, d: float) -> Any:
    """Tz(d) Tx(a) Rx(alpha): the constant part of a standard DH transform."""
    R = np.array([[1, 0, 0], [0, np.cos(alpha), -np.sin(alpha)], [0, np.sin(alpha), np.cos(alpha)]])
    return pin.SE3(R, np.array([a, 0.0, d]))


@pytest.fixture(scope="module")
def model():
    m = pin.Model()
    parent = 0
    placement = pin.SE3.Identity()
    for i, (alpha, a, d) in enumerate(WAM_DH):
        parent = m.addJoint(parent, pin.JointModelRZ(), placement, f"j{i + 1}")
        placement = _fixed(alpha, a, d)
    tool = m.addFrame(pin.Frame("tool", parent, placement, pin.FrameType.OP_FRAME))
    racket = m.addFrame(pin.Frame("racket", parent, placement * pin.SE3(np.eye(3), np.array([0, 0, RACKET_CENTRE_M])),
                                  pin.FrameType.OP_FRAME))
    return m, m.createData(), tool, racket


@settings(max_examples=60, deadline=None)
@given(Q)
def test_forward_kinematics_matches_pinocchio(model, q) -> None:
    m, d, tool, racket = model
    qa = np.array(q)
    pin.framesForwardKinematics(m, d, qa)
    T = wam.tool_pose(qa)
    np.testing.assert_allclose(T.t, d.oMf[tool].translation, atol=1e-12)
    np.testing.assert_allclose(T.R, d.oMf[tool].rotation, atol=1e-12)
    face = wam.racket_face_base(qa)
    np.testing.assert_allclose(face.centre, d.oMf[racket].translation, atol=1e-12)
    np.testing.assert_allclose(face.normal, d.oMf[racket].rotation[:, 0], atol=1e-12)


@settings(max_examples=40, deadline=None)
@given(Q)
def test_jacobian_matches_pinocchio_and_finite_differences(model, q) -> None:
    m, d, _tool, racket = model
    qa = np.array(q)
    J = wam.jacobian(qa)
    Jp = pin.computeFrameJacobian(m, d, qa, racket, pin.ReferenceFrame.LOCAL_WORLD_ALIGNED)
    np.testing.assert_allclose(J, Jp, atol=1e-10)
    h = 1e-6
    for i in range(7):
        dq = np.zeros(7)
        dq[i] = h
        fd = (wam.racket_face_base(qa + dq).centre - wam.racket_face_base(qa - dq).centre) / (2 * h)
        np.testing.assert_allclose(J[:3, i], fd, atol=1e-7)


def test_known_geometry() -> None:
    # ENVIRONMENT.md: at q = 0 the tool plate is 0.9109 m above the base.
    np.testing.assert_allclose(wam.tool_pose(np.zeros(7)).t, [0.0, 0.0, 0.9109], atol=1e-12)
    face = wam.racket_face(np.zeros(7))
    # Chair frame: straight up from the mount, racket centre 0.59 m past the tool plate.
    np.testing.assert_allclose(face.centre, np.add(WAM_MOUNT_XYZ, (0, 0, 0.9109 + RACKET_CENTRE_M)), atol=1e-12)
    # In the world, the chair at (1, 2) facing +y: the mount's 0.0794 m ends up along +y.
    w = wam.racket_face(np.zeros(7), (1.0, 2.0, np.pi / 2))
    np.testing.assert_allclose(w.centre[:2], [1.0, 2.0 + WAM_MOUNT_XYZ[0]], atol=1e-12)
    for f in (face, w):
        axes = np.stack([f.normal, f.long_axis, f.width_axis])
        np.testing.assert_allclose(axes @ axes.T, np.eye(3), atol=1e-12)
    rim = w.outline(16)
    local = np.array([w.local(p) for p in rim])
    np.testing.assert_allclose(local[:, 2], 0.0, atol=1e-12)
    assert np.max(np.abs(local[:, 0])) == pytest.approx(0.16)


def test_racket_velocity_is_the_derivative_of_the_centre() -> None:
    q = np.array([0.3, 0.9, -1.57, 0.2, -0.9, 0.1, 0.4])
    qd = np.array([3.9, -2.0, 0.0, -6.2, 0.0, 0.0, 0.0])
    chair = (0.5, -1.0, 1.2)
    h = 1e-6
    fd = (wam.racket_face(q + qd * h, chair).centre - wam.racket_face(q - qd * h, chair).centre) / (2 * h)
    np.testing.assert_allclose(wam.racket_velocity(q, qd, chair), fd, atol=1e-6)


def _knots(t, q, qd, qdd) -> wam.Knots:
    return wam.Knots(np.array(t, float), np.array(q, float), np.array(qd, float), np.array(qdd, float))


def _row(joint: int = 0, value: float = 0.0) -> list[float]:
    r = [0.0] * 7
    r[joint] = value
    return r


def test_check_knots_accepts_a_trapezoid_and_names_each_violation() -> None:
    z = _row()
    # base yaw: accelerate 0.5 s at 6 rad/s^2, then decelerate to rest.
    t = [0.0, 0.5, 1.0]
    q = [z, _row(0, 0.75), _row(0, 1.5)]
    qd = [z, _row(0, 3.0), z]
    assert wam.check_knots(_knots(t, q, qd, [_row(0, 6.0), _row(0, -6.0), z])) == ""
    assert "acceleration" in wam.check_knots(_knots(t, q, qd, [_row(0, 8.0), _row(0, -8.0), z]))
    jump = [z, _row(0, 1.5), _row(0, 1.5)]
    assert "discontinuous" in wam.check_knots(_knots(t, jump, qd, [_row(0, 6.0), _row(0, -6.0), z]))
    # The elbow turns inside the segment at -0.85 - 0.5 = -1.35, past its -0.9 limit, and comes back.
    k = _knots([0.0, 2.0], [_row(3, -0.85), _row(3, -0.85)], [_row(3, -1.0), _row(3, 1.0)], [_row(3, 1.0), z])
    assert "elbow position" in wam.check_knots(k)
    assert "velocity" in wam.check_knots(_knots([0.0, 1.0], [z, _row(6, 30.0)], [_row(6, 30.0)] * 2, [z, z]))


def test_knots_evaluate_is_exact_for_constant_acceleration() -> None:
    z = _row()
    k = _knots([0.0, 1.0], [z, _row(0, 1.0)], [z, _row(0, 2.0)], [_row(0, 2.0), z])
    q, qd, qdd = k.evaluate(0.5)
    assert q[0] == pytest.approx(0.25)
    assert qd[0] == pytest.approx(1.0)
    assert qdd[0] == 2.0
    q, qd, qdd = k.evaluate(5.0)
    assert q[0] == 1.0 and qd[0] == 2.0 and qdd[0] == 0.0
