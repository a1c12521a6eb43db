"""Process helpers shared by the benchmarks that start servers."""
from __future__ import annotations

import signal
import subprocess


def terminate(proc: subprocess.Popen, grace_s: float = 30.0) -> None:
    """SIGTERM (the server drains), then SIGKILL if it is still there after grace_s."""
    if proc.poll() is not None:
        return
    proc.send_signal(signal.SIGTERM)
    try:
        proc.wait(grace_s)
    except subprocess.TimeoutExpired:
        proc.kill()
        proc.wait(10)
