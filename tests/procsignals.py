"""Whether another process catches a signal yet, from /proc/PID/status: the tests that signal a command at its
first moment wait for this, not for a sleep, so they signal it before anything else has happened."""

from __future__ import annotations

import signal
import time
from pathlib import Path
from subprocess import Popen


def catches(pid: int, sig: signal.Signals) -> bool:
    caught = next(line for line in Path(f"/proc/{pid}/status").read_text().splitlines() if line.startswith("SigCgt:"))
    return bool(int(caught.split()[1], 16) >> (sig - 1) & 1)


def wait_until_it_catches(process: Popen, sig: signal.Signals, timeout: float = 60.0) -> None:
    deadline = time.monotonic() + timeout
    while not catches(process.pid, sig):
        assert process.poll() is None and time.monotonic() < deadline, process.communicate()[0]
        time.sleep(0.001)
