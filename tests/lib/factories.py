"""One valid example of every message, for tests of the schemas and the bus."""

from __future__ import annotations

from esther_shared import schemas as s

I3 = ((1e-4, 0.0, 0.0), (0.0, 1e-4, 0.0), (0.0, 0.0, 4e-3))
Q0 = (0.0, 0.5, 1.57, 0.0, -0.9, 0.0, 0.0)


def examples() -> list[s.Message]:
    return [
        s.BallDetection(
            rig_id="rig1", seq=3, stamp=10.0, position=(7.5, 0.2, 1.3), covariance=I3,
            pixel_left=(640.2, 300.1), pixel_right=(610.9, 300.3), radius_px=6.2, depth=7.9,
            published=10.03, timings=s.DetectionTimings(rectify_ms=2.0, detect_ms=8.0, stereo_ms=0.5, total_ms=11.0),
        ),
        s.BallState(stamp=10.0, flight_id=1, position=(7.0, 0.1, 1.2), velocity=(-8.0, 0.1, 2.0),
                    lift=(0.0, 0.0, 0.3), position_covariance=I3, velocity_covariance=I3, bounced=False, detections=4),
        s.BallPrediction(stamp=10.0, flight_id=1, plane_x=0.5, crosses=True, t_cross=11.9, t_cross_std=0.02,
                         point=(0.5, 0.3, 1.3), covariance=((0, 0, 0), (0, 0.01, 0), (0, 0, 0.01)),
                         velocity=(-6.0, 0.1, -1.0), bounces_before=1, confident=False,
                         trajectory=((10.0, 7.0, 0.1, 1.2), (10.1, 6.2, 0.11, 1.35))),
        s.HitPlane(stamp=1.0, plane_x=0.6),
        s.StrokePlan(stamp=10.0, flight_id=1, plan_id=2, status=s.PlanStatus.PLANNED, contact_point=(0.5, 0.3, 1.3),
                     t_contact=11.9, t_trigger=11.3, q_start=Q0, q_contact=Q0, q_end=Q0, racket_speed=10.2,
                     aim_point=(20.0, 0.0, 0.0)),
        s.BaseGoal(stamp=10.0, x=0.3, y=-0.4, yaw=0.0, arrive_by=11.5, flight_id=1),
        s.BaseCommand(stamp=10.0, seq=5, left=1.0, right=-1.0),
        s.BaseState(stamp=10.0, x=0.0, y=0.0, yaw=0.0, v=0.0, omega=0.0, pose_covariance=I3, mode=s.RobotMode.IDLE),
        s.ArmCommand(stamp=10.0, plan_id=2, start=11.3, points=(
            s.JointTrajectoryPoint(t=0.0, q=Q0, qd=(0.0,) * 7, qdd=(0.0,) * 7),
            s.JointTrajectoryPoint(t=0.002, q=Q0, qd=(0.0,) * 7, qdd=(0.0,) * 7))),
        s.ArmState(stamp=10.0, q=Q0, qd=(0.0,) * 7, status=s.ArmStatus.HOLDING, plan_id=0),
        s.ModeState(stamp=1.0, mode=s.RobotMode.IDLE, source="boot"),
        s.ModeRequest(stamp=1.0, mode=s.RobotMode.AUTONOMOUS, requester="ops"),
        s.ModeReply(stamp=1.0, accepted=False, mode=s.RobotMode.IDLE, reason="fusion not healthy"),
        s.EStop(stamp=1.0, engaged=True, source="ops", reason="test"),
        s.Health(stamp=1.0, service="fusion", instance="0", level=s.HealthLevel.OK),
        s.ServiceStats(stamp=1.0, service="fusion", instance="0", uptime_s=3.0, topics=(
            s.TopicStats(key="esther/esther/ball/state", direction="out", count=3, rejected=0, rate_hz=100.0),)),
        s.SimTruth(stamp=1.0, ball_in_play=True, ball_position=(9.0, 0.0, 1.0), ball_velocity=(-8.0, 0.0, 1.0),
                   ball_spin=(0.0, 100.0, 0.0), base_x=0.0, base_y=0.0, base_yaw=0.0, base_v=0.0, base_omega=0.0,
                   arm_q=Q0, racket_centre=(0.3, -0.8, 1.2), racket_normal=(1.0, 0.0, 0.0)),
        s.TrialEvent(stamp=1.0, trial=0, kind=s.TrialEventKind.OUTCOME, position=(20.0, 0.0, 0.0),
                     velocity=(0.0, 0.0, 0.0), outcome=s.TrialOutcome.SUCCESS),
        s.ChairMotorCommand(stamp=1.0, left_turns_s=2.0, right_turns_s=-2.0),
        s.EncoderSample(stamp=1.0, left_counts=8192, right_counts=-40),
        s.ImuSample(stamp=1.0, gyro=(0.0, 0.0, 0.1), accel=(0.2, 0.0, 9.81)),
        s.LidarScan(stamp=1.0, duration_s=0.05, count=1, points_b64="AACAPwAAAEAAAEBA"),
        s.ArmSetpoint(stamp=1.0, q=Q0, qd=(0.0,) * 7, qdd=(0.0,) * 7),
        s.ArmFeedback(stamp=1.0, q=Q0, qd=(0.0,) * 7),
    ]
