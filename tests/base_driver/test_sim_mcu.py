"""The simulated microcontroller under a loaded host: its loop keeps time, its encoders keep counting."""

from __future__ import annotations

import itertools

from esther_base_driver.sim_mcu import SimMcuLink, SimMcuSettings, SimOdrive
from esther_shared import schemas as s
from esther_shared.bus.memory import MemoryNetwork
from esther_shared.keys import Keys
from esther_shared.scheduler import VirtualScheduler


def _link() -> tuple[SimMcuLink, VirtualScheduler]:
    sched = VirtualScheduler()
    bus = MemoryNetwork().bus("base_driver", sched, sched.clock)
    link = SimMcuLink(SimMcuSettings(), bus, sched, sched.clock, Keys("esther"))
    link.connect()
    return link, sched


def test_a_host_stall_does_not_stop_the_boards_loop() -> None:
    """A host that stalls 200 ms and then polls finds the statuses of every loop it missed, each
    stamped with its own time: the board kept its 250 Hz, as a real one does beside a busy host."""
    link, sched = _link()
    sched.run_until(0.1)
    before = link.poll()
    assert before, "the board reports while the host runs"
    sched.clock.advance(0.2)  # the host process is starved: no timer runs
    after = link.poll()
    assert 45 <= len(after) <= 51
    gaps = {b.t_us - a.t_us for a, b in itertools.pairwise(after)}
    assert gaps == {4000}
    assert after[0].t_us - before[-1].t_us == 4000
    link.close()


def test_a_stall_longer_than_the_catch_up_is_a_gap_not_a_flood() -> None:
    link, sched = _link()
    sched.run_until(0.1)
    link.poll()
    sched.clock.advance(3.0)
    got = link.poll()
    assert 1 <= len(got) <= 2  # the board's latest loop: the host still hears from it
    link.close()


def test_encoder_counts_carry_on_through_a_delivery_gap() -> None:
    """Samples from the world stop arriving for 120 ms (the world's process starved): the counts the
    firmware reads go on at the wheels' last speed instead of standing still and then jumping."""
    sched = VirtualScheduler()
    od = SimOdrive(lambda m: None, sched.clock)
    for i in range(3):
        od.encoder_sample(s.EncoderSample(stamp=i * 0.004, left_counts=100 * i, right_counts=-50 * i))
    od.read_t = 0.008 + 0.120
    assert od.count_now(0) == 200 + 3000 and od.count_now(1) == -100 - 1500
    od.read_t = 0.008 + 5.0  # a world stalled for seconds: held where the carry ends
    assert od.count_now(0) == 200 + 25000


def test_a_board_behind_the_court_reads_between_samples_that_have_arrived() -> None:
    """board_lag_ms: the read falls between two samples and is interpolated; the status frames carry
    the court's microseconds (modulo 2^32) of the read."""
    sched = VirtualScheduler()
    bus = MemoryNetwork().bus("base_driver", sched, sched.clock)
    link = SimMcuLink(SimMcuSettings(board_lag_ms=100.0), bus, sched, sched.clock, Keys("esther"))
    link.connect()
    assert link.odrive is not None
    for i in range(60):  # 0.24 s of samples at 250 Hz, a wheel at 1000 counts/s... and speeding up
        t = i * 0.004
        link.odrive.encoder_sample(s.EncoderSample(stamp=t, left_counts=round(1000 * t + 5000 * t * t),
                                                   right_counts=0))
    link.odrive.read_t = 0.1022  # between the samples at 0.100 and 0.104
    c = link.odrive.count_now(0)
    assert abs(c - (1000 * 0.1022 + 5000 * 0.1022 ** 2)) <= 1.0
    sched.run_until(0.3)
    frames = link.poll()
    ages_us = [(300_000 - f.t_us) & 0xFFFFFFFF for f in frames]  # its first loops were before 0
    assert frames and 100_000 <= min(ages_us) <= 104_000 and max(ages_us) <= 400_000
    link.close()


def test_the_simulated_odrive_passes_changes_at_once_and_repeats_only_every_100_ms() -> None:
    sched = VirtualScheduler()
    sent: list[s.ChairMotorCommand] = []
    od = SimOdrive(sent.append, sched.clock)
    od.write(b"w axis0.requested_state 8\nw axis1.requested_state 8\n")
    for i in range(50):  # 200 ms of the firmware's loop: the same setpoints, then a change
        sched.clock.set(i * 0.004)
        v = 1.0 if i < 40 else 2.0
        od.write(b"v 0 %.4f\nv 1 %.4f\n" % (v, v))
    stamps = [round(m.stamp, 3) for m in sent]
    assert stamps == [0.0, 0.1, 0.16]  # the first, the repeat at 100 ms, the change at once
    assert sent[-1].left_turns_s == 2.0
