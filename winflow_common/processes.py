"""Starting and stopping node processes the way a terminal does (no ROS import).

Children run in process groups of their own (a Ctrl-C meant for one node reaches only that node)
and, on Linux, get SIGTERM when the process that started them dies, even by SIGKILL: a killed main
job or test never leaves a sim or policy running on its ROS domain. A stopping process catches
SIGINT and SIGTERM as a flag it polls between callbacks (catch_stop_signals), never as an
exception raised wherever its main thread happens to be.
"""
from __future__ import annotations

import ctypes
import functools
import os
import signal
import subprocess
import sys
from contextlib import contextmanager
from typing import IO, Callable, Iterator, Sequence

STOP_SIGNALS = (signal.SIGINT, signal.SIGTERM)
_PR_SET_PDEATHSIG = 1
# Resolved once in the parent: the function that runs between fork and exec must not import or allocate.
_prctl = ctypes.CDLL(None, use_errno=True).prctl if sys.platform.startswith("linux") else None


def die_with_parent(parent_pid: int) -> None:
    """In a child process: get SIGTERM when its parent `parent_pid` dies, even by SIGKILL (Linux; elsewhere
    a no-op). Exits at once if the parent died before the signal was set.

    Safe between fork and exec (no import, no allocation beyond the call).
    """
    if _prctl is None:
        return
    _prctl(_PR_SET_PDEATHSIG, int(signal.SIGTERM), 0, 0, 0)
    if os.getppid() != parent_pid:
        os._exit(1)


def start_process_group(command: Sequence[str], env: dict[str, str],
                        output: IO[bytes] | int = subprocess.DEVNULL) -> subprocess.Popen:
    """Start `command` in its own process group, stdout and stderr to `output`, dying with this process."""
    return subprocess.Popen(list(command), env=env, stdout=output, stderr=subprocess.STDOUT,
                            start_new_session=True, preexec_fn=functools.partial(die_with_parent, os.getpid()))


def stop_process_group(process: subprocess.Popen, timeout: float,
                       on_kill: Callable[[], None] | None = None) -> int | None:
    """SIGINT the process group (a clean rclpy shutdown), SIGKILL it if it has not exited after `timeout` s.

    The process must have been started with start_process_group. Returns its exit code;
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


class StopRequest:
    """Which stop signal arrived (None: none yet); true once one did."""

    def __init__(self) -> None:
        self.signum: int | None = None

    def __bool__(self) -> bool:
        return self.signum is not None

    @property
    def name(self) -> str:
        return signal.Signals(self.signum).name if self.signum is not None else "no signal"


@contextmanager
def catch_stop_signals() -> Iterator[StopRequest]:
    """While active, SIGINT and SIGTERM only set the StopRequest it yields; then the old handlers return.

    Python runs a handler between two bytecodes of the main thread, even inside a C extension's
    callback into Python: raising there (KeyboardInterrupt) can break the extension's call, while
    setting a flag cannot.
    """
    request = StopRequest()

    def record(signum: int, _frame: object) -> None:
        request.signum = signum

    previous = {signum: signal.signal(signum, record) for signum in STOP_SIGNALS}
    try:
        yield request
    finally:
        for signum, handler in previous.items():
            signal.signal(signum, handler)
