"""The LiDAR sources: a Velodyne Puck's UDP packets (built here from the documented format, sent over
a real localhost socket) and the simulated world's scans on the bus, both as the node's Scan."""

from __future__ import annotations

import math
import socket
import struct
from collections.abc import Iterator

import numpy as np
import pytest
from bd_vlp16 import ELEVATION_DEG, HOUR_US, PACKET_US, VERTICAL_OFFSET_MM, PuckStream, expected_point, rings_scene

from esther_base_driver.lidar_source import (
    MAX_GAP_S,
    LidarError,
    PuckClock,
    Scan,
    SimLidarSource,
    VelodyneSettings,
    VelodyneSource,
    check_packet,
)
from esther_shared.clock import VirtualClock
from esther_shared.keys import Keys
from esther_shared.scheduler import VirtualScheduler
from esther_sim.sensors import LidarModel, load_map, pack_points
from esther_stack.harness import Harness

# Each laser its own range, off the 2 mm grid, so the quantisation shows (and lasers are told apart).
RANGES = tuple(4.0 + 0.5 * i + 0.0013 for i in range(16))
HOST_OFFSET_S = 1000.0  # host clock - sensor clock
MIN_LATENCY_S = 0.0002


class Puck:
    """A VelodyneSource on a virtual clock, fed by a real UDP socket on localhost."""

    def __init__(self, **settings: float) -> None:
        self.clock = VirtualClock()
        self.scheduler = VirtualScheduler(self.clock)
        self.scans: list[Scan] = []
        self.src = VelodyneSource(VelodyneSettings(host="127.0.0.1", port=0, **settings),
                                  self.scans.append, self.scheduler, self.clock)
        self.src.connect()
        self.tx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.rng = np.random.default_rng(4)

    def send(self, data: bytes, arrival: float | None = None) -> None:
        """Send one datagram; the source reads it (at ``arrival`` on the host clock, if given)."""
        if arrival is not None:
            self.clock.set(max(self.clock.now(), arrival))
        before = self.src.packets + sum(self.src.dropped.values())
        self.tx.sendto(data, self.src.address)
        for _ in range(1000):  # loopback delivers at once; be patient with a busy machine all the same
            self.src.poll()
            if self.src.packets + sum(self.src.dropped.values()) > before:
                return
        raise AssertionError("the datagram never arrived")

    def stream(self, stream: PuckStream, n: int) -> None:
        """``n`` packets, each read after a random transport delay (every 5th after the shortest)."""
        for i in range(n):
            t_sensor, data = stream.next()
            lat = MIN_LATENCY_S if i % 5 == 0 else MIN_LATENCY_S + float(self.rng.uniform(0.0, 0.004))
            self.send(data, t_sensor + HOST_OFFSET_S + lat)

    def close(self) -> None:
        self.src.close()
        self.tx.close()


@pytest.fixture
def puck() -> Iterator[Puck]:
    p = Puck()
    yield p
    p.close()


def revolution_packets(rate_hz: float = 20.0) -> int:
    return math.ceil(1e6 / rate_hz / PACKET_US)


def test_revolutions_from_udp_packets_across_the_hour(puck: Puck) -> None:
    """Three revolutions, the sensor's clock passing the top of the hour during the second."""
    stream = PuckStream(rings_scene(RANGES), az0_deg=200.0, t0_us=HOUR_US - 40_000)
    puck.stream(stream, 4 * revolution_packets() + 2)
    assert puck.src.dropped == {}
    assert len(puck.scans) == 3, puck.src.summary()  # the partial one before the first wrap is not delivered
    off = HOST_OFFSET_S + MIN_LATENCY_S  # what the clock mapping can know: the shortest delay is unseen
    assert puck.src.puck_clock.offset == pytest.approx(off, abs=1e-6)
    firings_per_rev = 1e6 / 20.0 / (PACKET_US / 24)
    for n, scan in enumerate(puck.scans, start=1):
        # stamp: the azimuth's wrap on the host clock (the sensor's hour unwrapped); one turn long
        assert scan.stamp == pytest.approx(stream.wrap_time_s(n) + off, abs=2e-6)
        assert scan.duration_s == pytest.approx(0.05, abs=5e-6)
        assert scan.points.dtype == np.float64 and scan.points.shape[1] == 3
        assert abs(len(scan.points) - 16 * firings_per_rev) <= 32  # every laser of every firing
        times = scan.times_s
        assert times is not None and times.shape == (len(scan.points),)
        assert np.all(np.diff(times) >= 0) and 0.0 <= times[0] < 1e-4 and scan.duration_s - 1e-4 < times[-1]
        # the Puck turns clockwise: each point's azimuth follows from its time
        t_sensor = scan.stamp - off + times
        az = np.mod(stream.az0_deg + stream.deg_per_us * (t_sensor * 1e6 - stream.t0_us), 360.0)
        lasers = np.array([int(np.argmin([np.linalg.norm(p - expected_point(RANGES[i], i, a)) for i in range(16)]))
                           for p, a in zip(scan.points, az, strict=True)])
        origin_z = np.array(VERTICAL_OFFSET_MM)[lasers] * 1e-3
        rel = scan.points - np.column_stack((np.zeros((len(lasers), 2)), origin_z))
        # ranges within the format's 2 mm quantisation (half a step off), elevations the laser's
        rng_err = np.linalg.norm(rel, axis=1) - np.array(RANGES)[lasers]
        assert np.abs(rng_err).max() <= 1.0e-3 + 1e-5
        el = np.degrees(np.arctan2(rel[:, 2], np.hypot(rel[:, 0], rel[:, 1])))
        assert np.abs(el - np.array(ELEVATION_DEG)[lasers]).max() < 1e-3
        # azimuths those of the turn at the point's time, to the packet's 0.01 deg resolution (a
        # firing's azimuth is interpolated between two block azimuths, each rounded by up to 0.005)
        az_err = (np.degrees(np.mod(-np.arctan2(rel[:, 1], rel[:, 0]), 2 * math.pi)) - az + 180.0) % 360.0 - 180.0
        assert np.abs(az_err).max() < 0.02
        counts = np.bincount(lasers, minlength=16)
        assert counts.max() - counts.min() <= 2
    # the ring elevations (the beams' origins sit the manual's vertical offsets off the axis)
    p = puck.scans[0].points
    rxy = np.hypot(p[:, 0], p[:, 1])
    elev = {round(math.degrees(math.atan2(z - VERTICAL_OFFSET_MM[i] * 1e-3, r)))
            for i in range(16) for z, r in zip(p[:, 2], rxy, strict=True)
            if abs(math.hypot(z - VERTICAL_OFFSET_MM[i] * 1e-3, r) - RANGES[i]) < 2e-3}
    assert elev == set(ELEVATION_DEG)


def test_revolutions_at_10_hz(puck: Puck) -> None:
    """The rate comes from the packets: a Puck set to 600 rpm gives 0.1 s revolutions."""
    stream = PuckStream(rings_scene(RANGES), rate_hz=10.0, az0_deg=10.0, t0_us=5_000_000)
    puck.stream(stream, 2 * revolution_packets(10.0) + 2)
    assert len(puck.scans) == 1
    assert puck.scans[0].duration_s == pytest.approx(0.1, abs=5e-6)


def test_no_return_is_no_point(puck: Puck) -> None:
    """Distance 0 (nothing within range) yields no point; the others keep their times."""
    ranges = tuple(r if i % 2 else 0.0 for i, r in enumerate(RANGES))
    stream = PuckStream(rings_scene(ranges), t0_us=1_000_000)
    puck.stream(stream, 2 * revolution_packets() + 2)
    assert len(puck.scans) == 1
    assert abs(len(puck.scans[0].points) - 8 * 1e6 / 20.0 / (PACKET_US / 24)) <= 16


def test_malformed_packets_are_counted_and_dropped(puck: Puck) -> None:
    stream = PuckStream(rings_scene(RANGES), t0_us=2_000_000)
    t_sensor, good = stream.next()
    t_host = t_sensor + HOST_OFFSET_S
    bad = {
        "length": [good[:600], good + b"\0", b""],
        "block_flag": [good[:500] + b"\x00\x00" + good[502:]],
        "azimuth": [good[:2] + struct.pack("<H", 36000) + good[4:]],
        "product": [good[:-1] + b"\x21"],  # an HDL-32E's
        "return_mode": [good[:-2] + b"\x39" + good[-1:]],  # dual return
        "timestamp": [good[:1200] + struct.pack("<I", HOUR_US) + good[1204:]],
    }
    for why, datagrams in bad.items():
        for d in datagrams:
            assert check_packet(d) == why
            puck.send(d, t_host)
    rng = np.random.default_rng(0)
    for _ in range(20):  # noise on the port
        puck.send(rng.integers(0, 256, 1206, dtype=np.uint8).tobytes(), t_host)
    assert sum(puck.src.dropped.values()) == 28 and puck.src.packets == 0
    # the stream goes on
    puck.stream(stream, 2 * revolution_packets() + 2)
    assert len(puck.scans) == 1 and puck.src.packets == 2 * revolution_packets() + 2


@pytest.mark.parametrize("lost", [1, 5, 10, 45])
def test_lost_packets(puck: Puck, lost: int) -> None:
    """A few lost packets (up to MAX_GAP_S: 7 at 20 Hz) leave a full-length revolution short of their
    points; a lost sector drops the revolution it falls in (counted), and those after are whole."""
    stream = PuckStream(rings_scene(RANGES), t0_us=3_000_000)
    n = revolution_packets()
    puck.stream(stream, n + 20)
    for _ in range(lost):
        stream.next()
    puck.stream(stream, 3 * n)
    full = 16 * 1e6 / 20.0 / (PACKET_US / 24)
    assert all(abs(s.duration_s - 0.05) < 1e-5 for s in puck.scans)
    if (lost + 1) * PACKET_US * 1e-6 <= MAX_GAP_S:
        assert len(puck.scans) == 3 and puck.src.dropped == {}
        assert min(len(s.points) for s in puck.scans) >= full - 16 * 24 * lost - 32
    else:
        assert puck.src.dropped == {"incomplete_scan": 1}
        assert len(puck.scans) >= 1 and all(abs(len(s.points) - full) <= 32 for s in puck.scans)


def test_port_in_use_names_the_port() -> None:
    holder = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    holder.bind(("127.0.0.1", 0))
    port = holder.getsockname()[1]
    clock = VirtualClock()
    src = VelodyneSource(VelodyneSettings(host="127.0.0.1", port=port), lambda s: None, VirtualScheduler(clock), clock)
    try:
        with pytest.raises(LidarError, match=rf"UDP 127\.0\.0\.1:{port}.*in use"):
            src.connect()
    finally:
        holder.close()
    with src:  # free again: context management opens and closes it
        assert src.address == ("127.0.0.1", port)
    assert src._sock is None


def test_clock_offset_is_the_earliest_arrival_and_follows_jumps() -> None:
    clock = PuckClock(window_s=2.0)
    rng = np.random.default_rng(1)
    t_us = HOUR_US - 1_000_000
    for i in range(4000):  # 5.3 s: across the top of the hour
        t = (t_us + i * 1327) % HOUR_US
        lat = 0.0005 + float(rng.exponential(0.002))
        arrival = 500.0 + (HOUR_US - 1_000_000 + i * 1327) * 1e-6 + lat
        host = clock.host_time(t, arrival)
        assert host <= arrival
    assert clock.offset == pytest.approx(500.0 + 0.0005, abs=2e-4)
    # the sensor's clock jumps 10 s forward (a GPS fix): taken at once
    base = (HOUR_US - 1_000_000 + 4000 * 1327) * 1e-6
    host = clock.host_time(round((base + 10.0) * 1e6) % HOUR_US, 500.0 + base + 0.0005)
    assert host == pytest.approx(500.0 + base + 0.0005, abs=1e-6)


def test_contract_both_sources_deliver_the_same_scan() -> None:
    """The simulated world's scans and the Puck's give the node the same kind of revolution."""
    h = Harness(seed=1)
    keys = Keys()
    bus = h.bus("world")
    got: list[Scan] = []
    sim = SimLidarSource(got.append, h.clock, h.bus("driver"), keys)
    with sim:
        model = LidarModel(load_map())
        pts = model.scan((0.0, 0.0, 0.0), (0.0, 0.0, 0.0))
        bus.publisher(keys.sim_lidar).put(pack_points(pts, 1.0, 0.05))
        h.run_for(0.01)
    p = Puck()
    try:
        p.stream(PuckStream(rings_scene(RANGES), t0_us=7_000_000), 2 * revolution_packets() + 2)
    finally:
        p.close()
    assert len(got) == 1 and len(p.scans) == 1
    for scan in (got[0], p.scans[0]):
        assert isinstance(scan, Scan)
        assert scan.points.dtype == np.float64 and scan.points.ndim == 2 and scan.points.shape[1] == 3
        assert np.isfinite(scan.points).all() and len(scan.points) > 1000
        assert math.isfinite(scan.stamp) and scan.duration_s == pytest.approx(0.05, abs=1e-4)
        assert scan.end == scan.stamp + scan.duration_s
        if scan.times_s is not None:
            assert scan.times_s.shape == (len(scan.points),)
            assert (scan.times_s >= 0).all() and (scan.times_s <= scan.duration_s).all()
    assert got[0].times_s is None  # the simulated sensor's rule: from the azimuth (counter-clockwise)
    assert sim.scans == 1 and p.src.scans == 1


def test_sim_source_counts_a_malformed_scan() -> None:
    h = Harness(seed=1)
    keys = Keys()
    got: list[Scan] = []
    sim = SimLidarSource(got.append, h.clock, h.bus("driver"), keys)
    sim.connect()
    msg = pack_points(np.zeros((10, 3)), 1.0, 0.05).model_copy(update={"count": 11})
    h.bus("world").publisher(keys.sim_lidar).put(msg)
    h.run_for(0.01)
    assert got == [] and sim.dropped == {"malformed": 1}
    sim.close()
    sim.close()
