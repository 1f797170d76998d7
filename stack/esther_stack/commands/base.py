"""``esther estop``, ``esther mode`` and ``esther bench base``."""

from __future__ import annotations

import bisect
import json
import math
import os
import subprocess
import sys
import threading
import time
from pathlib import Path
from typing import Annotated, Any, ClassVar

import typer

from esther_stack.cli import app, bench_app, fail

ROUTER_HELP = "router endpoint, e.g. tcp/192.168.1.10:7447"
CERTS_HELP = "mTLS as ops: directory with ca.pem, ops.pem, ops.key (esther certs init); default $ESTHER_CERTS"


def _bus(connect: str | None, certs: Path | None = None) -> Any:
    """(bus, scheduler), as the ``ops`` identity over mTLS when ``certs`` (or $ESTHER_CERTS) is given;
    a one-line error when no router answers."""
    from esther_stack.commands.ops import open_cli_bus

    return open_cli_bus(connect, certs)


@app.command()
def estop(
    release: Annotated[bool, typer.Option("--release", help="release the E-stop (the robot goes to idle)")] = False,
    reason: Annotated[str, typer.Option(help="why, for the log")] = "",
    connect: Annotated[str | None, typer.Option("--connect", help=ROUTER_HELP)] = None,
    certs: Annotated[Path | None, typer.Option("--certs", help=CERTS_HELP)] = None,
) -> None:
    """Engage the emergency stop (wheels commanded to zero), or release it into idle."""
    from esther_shared import schemas as s
    from esther_shared.keys import Keys

    bus, sched = _bus(connect, certs)
    try:
        keys = Keys()
        pub = bus.publisher(keys.estop_release if release else keys.estop)
        msg = s.EStop(stamp=time.time(), engaged=not release, source="ops", reason=reason[:200])
        alive = bus.alive_now(f"{keys.root}/alive/base_driver/*", timeout_s=1.0)
        for _ in range(3):  # a few copies: a lost sample must not lose an E-stop
            pub.put(msg.model_copy(update={"stamp": time.time()}))
            time.sleep(0.02)
        state = "released (idle)" if release else "engaged"
        typer.echo(f"E-stop {state}; base drivers alive: {len(alive)}")
        if not alive:
            typer.echo("warning: no base driver answered on the bus: is the router running?", err=True)
            raise typer.Exit(1)
    finally:
        bus.close()
        sched.stop()


@app.command()
def mode(
    target: Annotated[str, typer.Argument(help="idle | manual | autonomous")],
    connect: Annotated[str | None, typer.Option("--connect", help=ROUTER_HELP)] = None,
    timeout_s: Annotated[float, typer.Option(help="wait this long for the base driver's reply")] = 2.0,
    certs: Annotated[Path | None, typer.Option("--certs", help=CERTS_HELP)] = None,
) -> None:
    """Ask the base driver for a mode; prints its reply (autonomous needs the RC switch at autonomous)."""
    from esther_shared import schemas as s
    from esther_shared.keys import Keys

    try:
        want = s.RobotMode(target)
    except ValueError:
        raise fail(f"unknown mode {target!r}: idle, manual or autonomous") from None
    if want == s.RobotMode.ESTOP:
        raise fail("use `esther estop` for the emergency stop")
    bus, sched = _bus(connect, certs)
    try:
        replies = bus.query(Keys().mode_request, s.ModeRequest(stamp=time.time(), mode=want, requester="ops"),
                            timeout_s=timeout_s)
    finally:
        bus.close()
        sched.stop()
    if not replies:
        raise fail("no base driver answered (is the router running, and the base driver?)", code=1)
    r = replies[0]
    verdict = "accepted" if r.accepted else "refused"
    typer.echo(f"{verdict}: mode {r.mode.value}" + (f" ({r.reason})" if r.reason else ""))
    if not r.accepted:
        raise typer.Exit(1)


# ---------------------------------------------------------------------------------------------
# bench


def _reach_times(distances: tuple[float, ...]) -> dict[str, Any]:
    """Time to reach straight goals in the harness: base driver + firmware (sim MCU) + sim chair."""
    from esther_base_driver.node import BaseDriverNode, BaseDriverSettings
    from esther_base_driver.planner import bang_bang_time
    from esther_base_driver.sim_mcu import SimMcuSettings
    from esther_shared import schemas as s
    from esther_shared.bus.core import Publisher
    from esther_shared.node import Node, ServiceSettings
    from esther_shared.robot import CHAIR
    from esther_sim.chair import ChairPlant
    from esther_sim.sensors import ChairWithSensors
    from esther_stack.harness import Harness

    class WorldSettings(ServiceSettings):
        with_lidar: bool = False

    class World(Node):
        service: ClassVar[str] = "bench_chair"
        settings_model = WorldSettings

        def start(self) -> None:
            k = self.ctx.keys
            self.plant = ChairPlant(None, self.ctx.rng, t=self.ctx.clock.now())
            self.sensors = ChairWithSensors(self.plant, self.ctx.rng,
                                            with_lidar=bool(getattr(self.settings, "with_lidar", False)))
            self.pubs: dict[type[s.Message], Publisher[Any]] = {
                s.EncoderSample: self.ctx.bus.publisher(k.sim_chair_encoders),
                s.ImuSample: self.ctx.bus.publisher(k.sim_chair_imu),
                s.LidarScan: self.ctx.bus.publisher(k.sim_lidar)}
            self.ctx.bus.subscribe(k.sim_chair_motor, lambda m, _k: self.plant.command_msg(m))
            self.trace: list[tuple[float, float, float, float, bool]] = []
            self.ctx.scheduler.call_every(0.0025, self.tick)

        def tick(self) -> None:
            for m in self.sensors.advance(self.ctx.clock.now()):
                self.pubs[type(m)].put(m)
            st = self.plant.state
            self.trace.append((st.t, st.x, st.y, st.v, any(st.slipping)))

    def run(d: float, settings: BaseDriverSettings, seed: int = 11, with_lidar: bool = False
            ) -> tuple[list[tuple[float, float, float, float, bool]], list[s.BaseState], float]:
        h = Harness(seed=seed)
        world = h.add(World, WorldSettings(with_lidar=with_lidar))
        h.add(BaseDriverNode, settings)
        bus = h.bus("bench")
        k = h.nodes[0].ctx.keys
        states: list[s.BaseState] = []
        bus.subscribe(k.base_state, lambda m, _k: states.append(m))
        h.run_for(1.0)  # standing still: the filter learns the IMU biases
        rep = bus.query(k.mode_request, s.ModeRequest(stamp=h.now, mode=s.RobotMode.AUTONOMOUS, requester="ops"))
        h.run_for(0.0)
        if not rep or not rep[0].accepted:
            raise RuntimeError(f"autonomous refused: {rep}")
        goal_pub = bus.publisher(k.base_goal)
        t0 = h.now
        for _ in range(400):
            goal_pub.put(s.BaseGoal(stamp=h.now, x=d, y=0.0, yaw=0.0, arrive_by=t0 + 2.0, flight_id=1))
            h.run_for(0.01)
        h.stop()
        return world.trace, states, t0

    def errors(trace: list[tuple[float, float, float, float, bool]], states: list[s.BaseState]
               ) -> tuple[float, float]:
        """(largest, final) distance between the estimate and the truth at the estimate's times."""
        times = [row[0] for row in trace]
        errs = []
        for m in states:
            i = min(bisect.bisect_left(times, m.stamp), len(trace) - 1)
            errs.append(math.hypot(m.x - trace[i][1], m.y - trace[i][2]))
        return max(errs), errs[-1]

    out: dict[str, Any] = {}
    for d in distances:
        trace, states, t0 = run(d, BaseDriverSettings(link=SimMcuSettings(), lidar={"enabled": False}))
        arrive = None
        for t, x, y, v, _ in trace:
            if t < t0:
                continue
            ok = math.hypot(x - d, y) < 0.02 and abs(v) < 0.05
            if ok and arrive is None:
                arrive = t - t0
            elif not ok:
                arrive = None
        t_min = bang_bang_time(d, CHAIR.accel_mps2, CHAIR.decel_mps2, CHAIR.v_max_mps)
        out[f"reach_{d:g}m_s"] = arrive
        out[f"reach_{d:g}m_over_bang_bang"] = (arrive / t_min) if arrive else None
        out[f"bang_bang_{d:g}m_s"] = t_min
        out[f"slip_samples_{d:g}m"] = sum(1 for *_, sl in trace if sl)
    # The localization figure: a 2 m dash planned at the full measured limits, so the tyres slip; over
    # several seeds (the slip differs run to run), with the LiDAR on the hall map (the driver's default,
    # as in the simulated court) and with wheels and IMU alone.
    for lidar in (True, False):
        full = BaseDriverSettings(link=SimMcuSettings(), accel_mps2=CHAIR.accel_mps2, decel_mps2=CHAIR.decel_mps2,
                                  lidar={"enabled": lidar})
        finals, worsts, slips = [], [], []
        for seed in DASH_SEEDS:
            trace, states, _ = run(2.0, full, seed=seed, with_lidar=lidar)
            worst, final = errors(trace, states)
            finals.append(final)
            worsts.append(worst)
            slips.append(sum(1 for *_, sl in trace if sl))
        tag = "dash_2m" if lidar else "dash_2m_no_lidar"
        out[f"{tag}_runs"] = len(DASH_SEEDS)
        out[f"{tag}_full_accel_slip_samples_min"] = min(slips)
        out[f"{tag}_localization_error_max_m"] = max(worsts)
        out[f"{tag}_localization_error_final_max_m"] = max(finals)
        out[f"{tag}_localization_error_final_median_m"] = float(sorted(finals)[len(finals) // 2])
        out[f"{tag}_localization_error_final_by_seed_m"] = {str(k): round(v, 4) for k, v in zip(DASH_SEEDS, finals,
                                                                                                 strict=True)}
        out[f"{tag}_localization_error_max_by_seed_m"] = {str(k): round(v, 4) for k, v in zip(DASH_SEEDS, worsts,
                                                                                               strict=True)}
    return out


DASH_SEEDS = (11, 12, 13, 14, 15)


def _watchdog_over_pty() -> float:
    """ms from the host's last command to the firmware commanding zero, over a pty with pyserial."""
    import tty

    from esther_base_driver import protocol as p
    from esther_base_driver.link import SerialLink, SerialLinkSettings
    from esther_base_driver.sim_mcu import load_firmware

    fw: Any = load_firmware()
    master, slave = os.openpty()
    tty.setraw(master)
    os.set_blocking(master, False)

    class Port:
        def read(self) -> bytes:
            try:
                return os.read(master, 4096)
            except BlockingIOError:
                return b""

        def write(self, data: bytes) -> None:
            os.write(master, data)

    class Odrive:
        def __init__(self) -> None:
            self.v = [0.0, 0.0]
            self.zero_at: float | None = None
            self.buf = b""

        def write(self, data: bytes) -> None:
            self.buf += data
            while b"\n" in self.buf:
                line, self.buf = self.buf.split(b"\n", 1)
                w = line.split()
                if w[0] == b"v":
                    self.v[int(w[1])] = float(w[2])
            if self.v == [0.0, 0.0]:
                self.zero_at = self.zero_at or time.monotonic()
            else:
                self.zero_at = None

        def readline(self) -> bytes:
            return b"0\r\n"

    class Rc:
        w: ClassVar[list[int]] = [1500, 1500, 1000, 1000]

        def widths(self) -> list[int]:
            return list(self.w)

    od, rc = Odrive(), Rc()
    firmware = fw.Firmware(Port(), od, rc, fw.Config())
    stop = threading.Event()

    def loop() -> None:
        t0 = time.monotonic()
        while not stop.is_set():
            firmware.step(int((time.monotonic() - t0) * 1e6))
            if firmware.mode == fw.MODE_IDLE and rc.w[2] == 1000:
                rc.w[2] = 2000
            time.sleep(0.004)

    th = threading.Thread(target=loop, daemon=True)
    th.start()
    try:
        with SerialLink(SerialLinkSettings(port=os.ttyname(slave))) as link:
            for seq in range(1, 60):
                link.send(p.WheelCommand(seq, 2.0, 2.0, enable=True))
                link.poll()
                time.sleep(0.01)
            t_last = time.monotonic()
            while od.zero_at is None and time.monotonic() < t_last + 1.0:
                link.poll()
                time.sleep(0.002)
            zero_at = od.zero_at
    finally:
        stop.set()
        th.join(2.0)
        os.close(master)
        os.close(slave)
    return (zero_at - t_last) * 1e3 if zero_at is not None else math.inf


def _estop_latency(port: int) -> dict[str, float]:
    """A router, the base driver (simulated MCU) in its own process and `esther estop` from the CLI."""
    from esther_shared import schemas as s
    from esther_shared.bus.settings import RouterSettings
    from esther_shared.bus.zenoh_bus import Router
    from esther_shared.keys import Keys

    endpoint = f"tcp/127.0.0.1:{port}"
    keys = Keys()
    env = dict(os.environ)
    exe = Path(sys.executable).with_name("esther")
    with Router(RouterSettings(listen=[endpoint])):
        svc = subprocess.Popen([str(exe), "service", "base_driver", "--set", "link.type=sim",
                                "--set", f"bus.connect=[{endpoint}]", "--set", "log_level=warning"],
                               env=env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        bus, sched = _bus(endpoint)
        cmds: list[tuple[float, s.BaseCommand]] = []
        bus.subscribe(keys.base_command, lambda m, _k: cmds.append((time.time(), m)))
        try:
            deadline = time.time() + 30.0
            accepted = False
            while time.time() < deadline and not accepted:
                rep = bus.query(keys.mode_request, s.ModeRequest(stamp=time.time(), mode=s.RobotMode.AUTONOMOUS,
                                                                 requester="ops"), timeout_s=1.0)
                accepted = bool(rep and rep[0].accepted)
                if not accepted:
                    time.sleep(0.3)
            if not accepted:
                raise RuntimeError("the base driver never accepted autonomous mode")
            goal = bus.publisher(keys.base_goal)
            t_end = time.time() + 1.5
            while time.time() < t_end:
                goal.put(s.BaseGoal(stamp=time.time(), x=3.0, y=0.0, yaw=0.0, arrive_by=time.time() + 2, flight_id=1))
                time.sleep(0.01)
            moving = [c for _, c in cmds[-20:] if c.left != 0.0]
            if not moving:
                raise RuntimeError("the chair was not being driven before the E-stop")
            estops: list[s.EStop] = []
            bus.subscribe(keys.estop, lambda m, _k: estops.append(m))
            time.sleep(0.3)
            n0 = len(cmds)
            subprocess.run([str(exe), "estop", "--connect", endpoint, "--reason", "bench"], env=env,
                           check=False, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, timeout=60)
            time.sleep(0.3)
            if not estops:
                raise RuntimeError("the CLI's E-stop was not seen on the bus")
            t_e = estops[0].stamp
            zero = next((c for _, c in cmds[n0:] if c.stamp >= t_e and c.left == 0.0 and c.right == 0.0), None)
            if zero is None:
                raise RuntimeError("no zero wheel command after the E-stop")
            return {"estop_to_zero_command_ms": (zero.stamp - t_e) * 1e3}
        finally:
            bus.close()
            sched.stop()
            svc.terminate()
            try:
                svc.wait(10)
            except subprocess.TimeoutExpired:
                svc.kill()


@bench_app.command("base")
def bench_base(
    json_out: Annotated[Path | None, typer.Option("--json", help="write the figures here")] = None,
    port: Annotated[int, typer.Option(help="router port on 127.0.0.1 for the E-stop measurement")] = 17471,
) -> None:
    """Reach times vs bang-bang, watchdog over a pty, E-stop from the CLI to zero command, localization."""
    result: dict[str, Any] = {"benchmark": "base",
                              "conditions": "harness: base driver + firmware (sim MCU) + sim chair plant and sensors; "
                                            "pty: firmware thread + pyserial; E-stop: router + base_driver process + "
                                            "`esther estop` process on 127.0.0.1"}
    result.update(_reach_times((0.5, 1.0, 2.0)))
    result["watchdog_zero_ms"] = _watchdog_over_pty()
    try:
        result.update(_estop_latency(port))
    except Exception as exc:
        result["estop_error"] = str(exc)
    result.update({"goal_reach_over_bang_bang": 1.1, "goal_watchdog_zero_ms": 250.0,
                   "goal_estop_to_zero_command_ms": 50.0, "goal_localization_error_m": 0.03})
    for k, v in result.items():
        typer.echo(f"{k:>38}: {v:.4f}" if isinstance(v, float) else f"{k:>38}: {v}")
    if json_out is not None:
        json_out.parent.mkdir(parents=True, exist_ok=True)
        json_out.write_text(json.dumps(result, indent=2))
