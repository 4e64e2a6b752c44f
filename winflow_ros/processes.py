"""Stopping child node processes the way a terminal's Ctrl-C does (no ROS import)."""
from __future__ import annotations

import os
import signal
import subprocess
from typing import Callable


def stop_process_group(process: subprocess.Popen, timeout: float,
                       on_kill: Callable[[], None] | None = None) -> int | None:
    """SIGINT the process group (a clean rclpy shutdown), SIGKILL it if it has not exited after `timeout` s.

    The process must have been started with start_new_session=True. Returns its exit code;
    `on_kill` is called before a SIGKILL, so callers can say that the process had to be killed.
    """
    if process.poll() is None:
        try:
            os.killpg(process.pid, signal.SIGINT)
            process.wait(timeout=timeout)
        except ProcessLookupError:
            pass
        except subprocess.TimeoutExpired:
            if on_kill is not None:
                on_kill()
            try:
                os.killpg(process.pid, signal.SIGKILL)
            except ProcessLookupError:
                pass
            process.wait(timeout=timeout)
    return process.returncode
