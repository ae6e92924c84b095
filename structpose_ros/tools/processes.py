"""Run a ROS 2 node as a child process and wait for it to be ready (no rclpy import).

Shipped with the tools: ``structpose demo`` and ``structpose bench node`` start
``relocalize`` (and the player and recorder) with it in processes of their own, as on a
robot, talking over DDS on the loopback interface only; the node tests use it too.
"""

from __future__ import annotations

import os
import random
import signal
import subprocess
import sys
import tempfile
import threading
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from structpose_ros.core.environment import resident_bytes

#: Fast DDS profile for camera-size images on one machine (also shipped as
#: ``config/fastdds_local_large_data.xml``). Fast DDS's default shared-memory segment is
#: 512 KiB, so a 640x480 rgb8 image (900 KiB) goes over UDP in 64 KiB fragments instead,
#: and best-effort (``sensor_data``) subscribers then lose about half of them on loopback.
#: This profile gives the shared-memory transport 16 MiB segments (and keeps UDP, on
#: 127.0.0.1 only, for discovery). Both the publisher's and the subscriber's processes
#: need it (FASTRTPS_DEFAULT_PROFILES_FILE); remove the whitelist to talk to other hosts.
FASTDDS_LARGE_DATA_PROFILE = """\
<?xml version="1.0" encoding="UTF-8" ?>
<!-- Fast DDS (rmw_fastrtps_cpp, ROS 2 Jazzy) profile for large images on one machine:
     shared memory with 16 MiB segments for data, UDPv4 on 127.0.0.1 for discovery.
     Use: export FASTRTPS_DEFAULT_PROFILES_FILE=<this file>, for the camera driver and the
     relocalize node alike. Generated from structpose_ros/tools/processes.py. -->
<profiles xmlns="http://www.eprosima.com/XMLSchemas/fastRTPS_Profiles">
  <transport_descriptors>
    <transport_descriptor>
      <transport_id>shm_large</transport_id>
      <type>SHM</type>
      <segment_size>16777216</segment_size>
      <maxMessageSize>16777216</maxMessageSize>
    </transport_descriptor>
    <transport_descriptor>
      <transport_id>udp_localhost</transport_id>
      <type>UDPv4</type>
      <sendBufferSize>4194304</sendBufferSize>
      <receiveBufferSize>4194304</receiveBufferSize>
      <interfaceWhiteList>
        <address>127.0.0.1</address>
      </interfaceWhiteList>
    </transport_descriptor>
  </transport_descriptors>
  <participant profile_name="structpose_large_data" is_default_profile="true">
    <rtps>
      <userTransports>
        <transport_id>shm_large</transport_id>
        <transport_id>udp_localhost</transport_id>
      </userTransports>
      <useBuiltinTransports>false</useBuiltinTransports>
    </rtps>
  </participant>
</profiles>
"""


def fastdds_profile_path() -> Path:
    """:data:`FASTDDS_LARGE_DATA_PROFILE` written to a file (once per machine and text)."""
    import hashlib

    digest = hashlib.sha256(FASTDDS_LARGE_DATA_PROFILE.encode()).hexdigest()[:12]
    path = Path(tempfile.gettempdir()) / f"structpose_fastdds_{digest}.xml"
    if not path.is_file() or path.read_text() != FASTDDS_LARGE_DATA_PROFILE:
        tmp = path.with_name(f"{path.name}.{os.getpid()}.tmp")
        tmp.write_text(FASTDDS_LARGE_DATA_PROFILE)
        os.replace(tmp, path)
    return path


def ros_environment(domain_id: int | None = None, base: dict[str, str] | None = None
                    ) -> dict[str, str]:
    """Environment for ROS processes that stay on this machine.

    ``ROS_DOMAIN_ID`` (random in 1..100 when None) separates concurrent runs;
    ``ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST`` keeps discovery on the loopback interface.
    (The children prepare their own process environment: they are entry points.) Unless the
    environment names a Fast DDS profile already, :data:`FASTDDS_LARGE_DATA_PROFILE` is
    used, so that camera-size images arrive with best-effort QoS too.
    """
    env = dict(os.environ if base is None else base)
    env.setdefault("FASTRTPS_DEFAULT_PROFILES_FILE", str(fastdds_profile_path()))
    env["ROS_DOMAIN_ID"] = str(random.randint(1, 100) if domain_id is None else domain_id)
    env["ROS_AUTOMATIC_DISCOVERY_RANGE"] = "LOCALHOST"
    env.pop("ROS_LOCALHOST_ONLY", None)  # deprecated in Jazzy; the range above replaces it
    env["PYTHONUNBUFFERED"] = "1"
    env.setdefault("RCUTILS_LOGGING_BUFFERED_STREAM", "0")
    return env


def ros_args(params: dict[str, object] | None = None, remaps: dict[str, str] | None = None,
             namespace: str | None = None) -> list[str]:
    """``--ros-args`` command-line arguments for parameters, remappings and a namespace."""
    args = ["--ros-args"]
    for name, value in (params or {}).items():
        args += ["-p", f"{name}:={_param_text(value)}"]
    for src, dst in (remaps or {}).items():
        args += ["-r", f"{src}:={dst}"]
    if namespace:
        args += ["-r", f"__ns:={namespace}"]
    return args


def _param_text(value: object) -> str:
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, (list, tuple)):
        # a ROS array holds one type: all floats as soon as one element is a float
        if any(isinstance(v, float) for v in value):
            value = [float(v) for v in value]
        return "[" + ", ".join(_param_text(v) for v in value) + "]"
    if isinstance(value, float):
        return repr(float(value))
    return str(value)


class NodeProcess:
    """A child process whose output goes to ``log_path`` (and is scanned for a ready text).

    Use as a context manager; :meth:`stop` sends SIGINT (the node's clean shutdown path),
    then SIGKILL after ``grace`` seconds.
    """

    def __init__(self, command: Sequence[str], log_path: str | os.PathLike,
                 env: dict[str, str] | None = None, cwd: str | os.PathLike | None = None,
                 echo: bool = False) -> None:
        self.command = list(command)
        self.log_path = Path(log_path)
        self.log_path.parent.mkdir(parents=True, exist_ok=True)
        self._log = open(self.log_path, "w", encoding="utf-8")
        self._lines: list[str] = []
        self._cond = threading.Condition()
        self._echo = echo
        self.proc = subprocess.Popen(self.command, stdout=subprocess.PIPE,
                                     stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL,
                                     env=env, cwd=cwd, text=True, bufsize=1)
        self._reader = threading.Thread(target=self._read, daemon=True)
        self._reader.start()

    @classmethod
    def python_module(cls, module: str, args: Sequence[str], log_path: str | os.PathLike,
                      env: dict[str, str] | None = None, **kwargs: Any) -> NodeProcess:
        """``python -m module args...`` with this interpreter."""
        return cls([sys.executable, "-m", module, *args], log_path, env, **kwargs)

    def _read(self) -> None:
        assert self.proc.stdout is not None
        for line in self.proc.stdout:
            self._log.write(line)
            self._log.flush()
            if self._echo:
                sys.stdout.write(line)
                sys.stdout.flush()
            with self._cond:
                self._lines.append(line)
                self._cond.notify_all()
        with self._cond:
            self._cond.notify_all()

    @property
    def output(self) -> str:
        """Everything the process printed so far."""
        with self._cond:
            return "".join(self._lines)

    def wait_for_text(self, text: str, timeout: float) -> bool:
        """Whether ``text`` appeared in the output within ``timeout`` s (False if it exited)."""
        deadline = time.monotonic() + timeout
        with self._cond:
            while True:
                if any(text in line for line in self._lines):
                    return True
                if self.proc.poll() is not None and not self._reader.is_alive():
                    return False
                left = deadline - time.monotonic()
                if left <= 0:
                    return False
                self._cond.wait(min(left, 0.2))

    def wait_ready(self, text: str, timeout: float) -> None:
        """Wait for ``text``; RuntimeError with the output tail when it does not come."""
        if not self.wait_for_text(text, timeout):
            state = (f"exited with code {self.proc.returncode}" if self.proc.poll() is not None
                     else f"not ready after {timeout:g} s")
            tail = "".join(self.output.splitlines(keepends=True)[-30:])
            raise RuntimeError(f"{' '.join(self.command[:4])}... {state}; output:\n{tail}")

    def alive(self) -> bool:
        """Whether the process is still running."""
        return self.proc.poll() is None

    def rss_bytes(self) -> int:
        """Resident memory of the process (Linux /proc), 0 when it has exited."""
        return resident_bytes(self.proc.pid)

    def stop(self, grace: float = 10.0) -> int:
        """SIGINT, wait ``grace`` s, then SIGKILL; returns the exit code."""
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGINT)
            try:
                self.proc.wait(grace)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait()
        self._reader.join(timeout=5)
        self._log.close()
        return self.proc.returncode

    def __enter__(self) -> "NodeProcess":
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop()
