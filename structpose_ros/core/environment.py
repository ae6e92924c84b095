"""Process facts: set-up before torch is imported, and a process's resident memory.

The set-up is done by the entry points only.

On 2-thread CPUs OpenMP threads that spin-wait between ops stall tiny ops by ~15 ms and take
the CPU from the executor and the camera driver; ``OMP_WAIT_POLICY=PASSIVE`` makes them
sleep. libgomp reads the variable once, when torch loads it, so :func:`prepare_process` must
run before the first ``import torch``; the ``structpose`` and ``relocalize`` entry points call
it first thing. A value the user set is kept.
"""

from __future__ import annotations

import os
import sys

#: Environment variables set (when unset) before torch loads.
PROCESS_ENVIRONMENT = {"OMP_WAIT_POLICY": "PASSIVE"}


def prepare_process() -> None:
    """Set :data:`PROCESS_ENVIRONMENT` defaults; warn when that comes too late for torch."""
    late = [k for k in PROCESS_ENVIRONMENT if k not in os.environ]
    if late and "torch" in sys.modules:
        print(f"structpose_ros: torch was imported before {', '.join(late)} was set; it may "
              "not take effect", file=sys.stderr)
    for key, value in PROCESS_ENVIRONMENT.items():
        os.environ.setdefault(key, value)


def resident_bytes(pid: int | str = "self") -> int:
    """Resident memory of process ``pid`` (Linux /proc), 0 when it is gone or unknown."""
    try:
        with open(f"/proc/{pid}/status", encoding="ascii") as f:
            for line in f:
                if line.startswith("VmRSS:"):
                    return int(line.split()[1]) * 1024
    except OSError:
        pass
    return 0
