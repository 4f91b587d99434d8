"""A private roscore on a free loopback port, for the ROS tests and the ROS benchmark (never a shared master)."""

from __future__ import annotations

import os
import signal
import socket
import subprocess
import time
from contextlib import contextmanager
from pathlib import Path
from typing import Iterator


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@contextmanager
def private_roscore(home: Path, timeout_s: float = 60.0) -> Iterator[dict]:
    """Starts `roscore -p PORT`, points this process's ROS environment at it, yields that environment
    (for child processes), and stops the master and restores the environment afterwards."""
    import rosgraph

    port = free_port()
    env = {"ROS_MASTER_URI": f"http://127.0.0.1:{port}", "ROS_HOSTNAME": "127.0.0.1", "ROS_HOME": str(home)}
    saved = {key: os.environ.get(key) for key in env}
    os.environ.update(env)
    core = subprocess.Popen(
        ["roscore", "-p", str(port)], stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, start_new_session=True
    )
    try:
        deadline = time.monotonic() + timeout_s
        while not rosgraph.is_master_online(master_uri=env["ROS_MASTER_URI"]):
            if core.poll() is not None or time.monotonic() > deadline:
                raise RuntimeError(f"roscore on port {port} did not come up")
            time.sleep(0.2)
        yield dict(os.environ)
    finally:
        os.killpg(core.pid, signal.SIGINT)
        try:
            core.wait(timeout=20)
        except subprocess.TimeoutExpired:
            os.killpg(core.pid, signal.SIGKILL)
        for key, value in saved.items():
            if value is None:
                os.environ.pop(key, None)
            else:
                os.environ[key] = value
