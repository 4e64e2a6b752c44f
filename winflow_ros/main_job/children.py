"""The node processes of the main job: their command lines, environment and lifetime (process groups)."""
from __future__ import annotations

import os
import shlex
import subprocess
import sys
from dataclasses import dataclass, field
from pathlib import Path
from typing import IO

from winflow_common.processes import start_process_group, stop_process_group

REPO_ROOT = Path(__file__).resolve().parents[2]
PACKAGE = "winflow_ros"
STOP_TIMEOUT = 15.0  # s for a process to exit after SIGINT before it is killed


def config_dir() -> Path:
    """config/ of the source tree, or of the installed package (share/winflow_ros/config)."""
    source = REPO_ROOT / "config"
    if source.is_dir():
        return source
    from ament_index_python.packages import get_package_share_directory

    return Path(get_package_share_directory(PACKAGE)) / "config"


@dataclass
class Child:
    """One node process, in its own process group, its output in a log file."""

    name: str
    command: list[str]
    log_path: Path
    process: subprocess.Popen = field(init=False)
    _log: IO[bytes] = field(init=False)

    def start(self, env: dict[str, str]) -> None:
        self._log = open(self.log_path, "wb")
        self.process = start_process_group(self.command, env, self._log)

    def alive(self) -> bool:
        return self.process.poll() is None

    def stop(self) -> int:
        """SIGINT (a clean rclpy shutdown), SIGKILL if it does not exit within STOP_TIMEOUT; the exit code."""
        stop_process_group(self.process, STOP_TIMEOUT, on_kill=lambda: print(
            f"[main_job] {self.name} did not stop on SIGINT within {STOP_TIMEOUT:.0f} s; killing it"))
        self._log.close()
        return self.process.returncode

    def log_tail(self, lines: int = 15) -> str:
        if not self._log.closed:  # stop() closes it
            self._log.flush()
        return "\n".join(self.log_path.read_text(errors="replace").splitlines()[-lines:])


def node_command(module: str, params_file: Path, overrides: dict[str, object]) -> list[str]:
    """`python -m module --ros-args --params-file FILE -p name:=value ...`."""
    command = [sys.executable, "-m", module, "--ros-args", "--params-file", str(params_file)]
    for name, value in overrides.items():
        command += ["-p", f"{name}:={ros_parameter_text(value)}"]
    return command


def ros_parameter_text(value: object) -> str:
    """A value as `-p name:=TEXT` parses it back with its type: floats always carry a '.' (1.0e-05, not 1e-05)."""
    if isinstance(value, float):
        mantissa, _, exponent = repr(value).partition("e")
        if "." not in mantissa:
            mantissa += ".0"
        return mantissa + (f"e{exponent}" if exponent else "")
    return str(value)


def run_environment(domain_id: int) -> dict[str, str]:
    """This job's environment for itself and every child: own domain, discovery on localhost only."""
    env = dict(os.environ)
    env["ROS_DOMAIN_ID"] = str(domain_id)
    env["ROS_AUTOMATIC_DISCOVERY_RANGE"] = "LOCALHOST"
    env["PYTHONPATH"] = os.pathsep.join(p for p in (str(REPO_ROOT), env.get("PYTHONPATH", "")) if p)
    env["PYTHONUNBUFFERED"] = "1"
    return env


def repository_relative(command: list[str]) -> str:
    """The command line with every argument that is a path under the repository (also the value of a
    `name:=path` parameter) written relative to it, so run.json holds no machine's folders."""
    def relative(argument: str) -> str:
        name, separator, value = argument.rpartition(":=")
        path = Path(value)
        if path.is_absolute() and path.is_relative_to(REPO_ROOT):
            return f"{name}{separator}{path.relative_to(REPO_ROOT)}"
        return argument
    return shlex.join(relative(argument) for argument in command)
