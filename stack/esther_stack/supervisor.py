"""Starts services as their own processes, watches them, and stops them all, whatever happens.

Used by ``esther sim``: each service is a separate OS process (its own zenoh session, as on a
court). A service that dies is reported with its exit code and the tail of its log; Ctrl-C,
SIGTERM or the end of the run stops every process (SIGTERM, then SIGKILL after a grace period),
including anything a service started itself (each runs in its own process group).
"""

from __future__ import annotations

import contextlib
import os
import signal
import subprocess
import sys
import time
from collections.abc import Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import IO

import yaml


def renice(pid: int, nice: int) -> bool:
    """Lower a process's priority by ``nice``; True if the kernel took it.

    Each service runs in its own session, and with the kernel's autogroup scheduling (the default on
    desktop and server distributions) a session's processes share one scheduling group: an ordinary
    nice value only weighs threads within their own group, the group's own nice
    (/proc/PID/autogroup) weighs it against the others. Both are set; either may be refused (no
    autogroup, a container's read-only /proc) without harm.
    """
    took = False
    with contextlib.suppress(OSError):
        Path(f"/proc/{pid}/autogroup").write_text(f"{nice}\n")
        took = True
    with contextlib.suppress(OSError):
        os.setpriority(os.PRIO_PROCESS, pid, nice)
        took = True
    return took


@dataclass
class Managed:
    name: str
    argv: list[str]
    log_path: Path
    proc: subprocess.Popen[bytes] | None = None
    log: IO[bytes] | None = None
    exit_code: int | None = None
    expected_exit: bool = False


@dataclass
class Death:
    name: str
    exit_code: int
    log_tail: str


@dataclass
class Supervisor:
    log_dir: Path
    grace_s: float = 5.0
    env: dict[str, str] = field(default_factory=dict)
    procs: list[Managed] = field(default_factory=list)
    # A nice value per service (start_service): lower priority for the processes that can wait.
    nice: dict[str, int] = field(default_factory=dict)

    def start_service(self, name: str, service: str, settings: dict[str, object]) -> Managed:
        """Run ``esther service SERVICE`` with ``settings`` written to a file beside the logs."""
        self.log_dir.mkdir(parents=True, exist_ok=True)
        cfg = self.log_dir / f"{name}.yaml"
        cfg.write_text(yaml.safe_dump(settings, sort_keys=True))
        argv = [sys.executable, "-m", "esther_stack", "service", service, "--config", str(cfg)]
        m = self.start(name, argv)
        if self.nice.get(service) and m.proc is not None:
            renice(m.proc.pid, self.nice[service])
        return m

    def start(self, name: str, argv: Sequence[str]) -> Managed:
        self.log_dir.mkdir(parents=True, exist_ok=True)
        m = Managed(name, list(argv), self.log_dir / f"{name}.log")
        m.log = m.log_path.open("wb")
        env = dict(os.environ, **self.env)
        env.setdefault("PYTHONUNBUFFERED", "1")
        m.proc = subprocess.Popen(m.argv, stdout=m.log, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL,
                                  env=env, start_new_session=True)
        self.procs.append(m)
        return m

    def deaths(self) -> list[Death]:
        """Services that exited on their own since the last call."""
        out = []
        for m in self.procs:
            if m.proc is None or m.exit_code is not None:
                continue
            code = m.proc.poll()
            if code is not None:
                m.exit_code = code
                if not m.expected_exit:
                    out.append(Death(m.name, code, self.tail(m)))
        return out

    def tail(self, m: Managed, lines: int = 15) -> str:
        try:
            text = m.log_path.read_text(errors="replace")
        except OSError:
            return ""
        return "\n".join(text.splitlines()[-lines:])

    def alive(self) -> list[str]:
        return [m.name for m in self.procs if m.proc is not None and m.proc.poll() is None]

    def stop_all(self) -> None:
        for m in self.procs:
            m.expected_exit = True
            if m.proc is not None and m.proc.poll() is None:
                with contextlib.suppress(ProcessLookupError):
                    os.killpg(m.proc.pid, signal.SIGTERM)
        t_end = time.monotonic() + self.grace_s
        for m in self.procs:
            if m.proc is None:
                continue
            try:
                m.proc.wait(max(0.0, t_end - time.monotonic()))
            except subprocess.TimeoutExpired:
                with contextlib.suppress(ProcessLookupError):
                    os.killpg(m.proc.pid, signal.SIGKILL)
                m.proc.wait(5.0)
            # Anything the service left in its group goes too.
            with contextlib.suppress(ProcessLookupError, PermissionError):
                os.killpg(m.proc.pid, signal.SIGKILL)
            if m.log is not None:
                m.log.close()

    @contextlib.contextmanager
    def running(self) -> Iterator[Supervisor]:
        """Stop everything on exit, on Ctrl-C and on SIGTERM."""
        old = signal.getsignal(signal.SIGTERM)

        def on_term(signum: int, frame: object) -> None:
            raise KeyboardInterrupt

        signal.signal(signal.SIGTERM, on_term)
        try:
            yield self
        finally:
            signal.signal(signal.SIGTERM, old)
            self.stop_all()
