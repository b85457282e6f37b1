"""What every benchmark records about the machine it ran on, and a free loopback port for the servers it
starts: one copy, so that every result file names the CPU the same way."""

from __future__ import annotations

import platform
import socket
from pathlib import Path


def cpu_model() -> str:
    """The CPU's model name (seeded model-based runs differ across CPUs: every result file records it)."""
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine()


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])
