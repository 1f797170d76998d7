"""Processes left behind: every test that starts services checks for them by a marker in their command line."""

from __future__ import annotations

import psutil


def leftovers(marker: str) -> list[str]:
    """'pid: command' of every process whose command line contains ``marker``."""
    out = []
    for p in psutil.process_iter(["pid", "cmdline"]):
        try:
            cmd = " ".join(p.info["cmdline"] or [])
        except (psutil.NoSuchProcess, psutil.AccessDenied):
            continue
        if marker in cmd:
            out.append(f"{p.info['pid']}: {cmd[:120]}")
    return out
