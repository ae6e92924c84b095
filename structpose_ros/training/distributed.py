"""Data-parallel training on torch.distributed: the ranks, their collectives, the launcher.

A run is data-parallel when torchrun (or ``structpose train --nproc N``, which runs
torchrun's launcher in-process) sets ``WORLD_SIZE`` > 1. Every rank prepares the same frames
and walks the same deterministic epoch order; ``batch_size`` is the *global* batch, and rank
r takes the r-th of ``world size`` equal slices of each batch, so N processes train with the
hyper-parameters of one (same steps, same learning rates) and DistributedDataParallel
averages the gradients (the gradient of the global batch's mean loss). Rank 0 decides what
all follow (the time budget's stop, the resume state) and alone writes logs and checkpoints.

Backends: NCCL with one rank per GPU (``cuda:LOCAL_RANK``), gloo on CPUs. A process-group
timeout (``timeout_s``) bounds every collective, so a rank that dies or hangs makes the
others fail within it instead of waiting forever.
"""

from __future__ import annotations

import os
import signal
import sys
import tempfile
import uuid
from dataclasses import dataclass
from datetime import timedelta
from typing import Any

import torch
import torch.distributed as dist

#: Seconds a collective may wait for a missing rank before the job fails.
DEFAULT_TIMEOUT_S = 60.0


@dataclass(frozen=True)
class World:
    """The place of this process in the job (one process: rank 0 of 1)."""

    rank: int = 0
    size: int = 1
    local_rank: int = 0

    @property
    def active(self) -> bool:
        """Whether there is more than one rank (collectives run)."""
        return self.size > 1

    @property
    def main(self) -> bool:
        """Whether this is rank 0: the one that logs, decides and writes."""
        return self.rank == 0

    def describe(self) -> str:
        """``rank R of N`` for messages."""
        return f"rank {self.rank} of {self.size}"


class DistributedError(RuntimeError):
    """A data-parallel run that cannot start or continue; the text names the rank."""


def world_from_env(environ: dict[str, str] | None = None) -> World:
    """The World that torchrun's ``RANK``, ``WORLD_SIZE``, ``LOCAL_RANK`` describe."""
    env = os.environ if environ is None else environ
    try:
        world = World(int(env.get("RANK", 0)), int(env.get("WORLD_SIZE", 1)),
                      int(env.get("LOCAL_RANK", 0)))
    except ValueError:
        raise DistributedError(f"RANK={env.get('RANK')!r}, WORLD_SIZE={env.get('WORLD_SIZE')!r}"
                               f", LOCAL_RANK={env.get('LOCAL_RANK')!r}: not integers") from None
    if world.size < 1 or not 0 <= world.rank < world.size:
        raise DistributedError(f"RANK={world.rank} is not in [0, WORLD_SIZE={world.size})")
    return world


def rank_device(world: World, device: torch.device) -> torch.device:
    """The device of this rank: ``cuda:LOCAL_RANK`` for CUDA (one rank per GPU), else ``device``."""
    if not world.active or device.type != "cuda":
        return device
    if world.local_rank >= torch.cuda.device_count():
        raise DistributedError(f"{world.describe()}: LOCAL_RANK {world.local_rank} but only "
                               f"{torch.cuda.device_count()} GPU(s): start one rank per GPU")
    return torch.device("cuda", world.local_rank)


def init(world: World, device: torch.device, timeout_s: float = DEFAULT_TIMEOUT_S) -> None:
    """Join the process group (NCCL on CUDA, gloo on CPU); nothing for one process."""
    if not world.active or dist.is_initialized():
        return
    if device.type == "cuda":
        torch.cuda.set_device(device)
    dist.init_process_group("nccl" if device.type == "cuda" else "gloo",
                            timeout=timedelta(seconds=timeout_s))


def shutdown() -> None:
    """Leave the process group (if joined)."""
    if dist.is_initialized():
        dist.destroy_process_group()


def broadcast_object(world: World, obj: Any) -> Any:
    """Rank 0's ``obj`` on every rank (pickled through the process group; trusted peers)."""
    if not world.active:
        return obj
    box = [obj]
    dist.broadcast_object_list(box, src=0)
    return box[0]


def broadcast_values(world: World, values: list[float], device: torch.device) -> list[float]:
    """Rank 0's float ``values`` on every rank."""
    if not world.active:
        return values
    t = torch.tensor(values, dtype=torch.float64, device=device)
    dist.broadcast(t, src=0)
    return t.tolist()


def all_sum(world: World, values: list[float], device: torch.device) -> list[float]:
    """The sum of ``values`` over the ranks, on every rank."""
    if not world.active:
        return values
    t = torch.tensor(values, dtype=torch.float64, device=device)
    dist.all_reduce(t)
    return t.tolist()


def all_gather_ints(world: World, value: int, device: torch.device) -> list[int]:
    """Every rank's ``value``, in rank order."""
    if not world.active:
        return [value]
    out = [torch.zeros(1, dtype=torch.int64, device=device) for _ in range(world.size)]
    dist.all_gather(out, torch.tensor([value], dtype=torch.int64, device=device))
    return [int(t.item()) for t in out]


def local_slice(world: World, batch: list[int]) -> list[int]:
    """The share of a global batch of frame indices for this rank (equal, contiguous)."""
    if len(batch) % world.size:
        raise DistributedError(f"a batch of {len(batch)} frames does not split into "
                               f"{world.size} equal shares")
    share = len(batch) // world.size
    return batch[world.rank * share:(world.rank + 1) * share]


def launch_local(nproc: int, argv: list[str]) -> int:
    """Run ``structpose train ARGV`` as ``nproc`` ranks on this machine (torchrun --standalone).

    Returns 0, or 1 after one line per failed rank naming it and how it ended.
    """
    from torch.distributed.elastic.multiprocessing import DefaultLogsSpecs
    from torch.distributed.elastic.multiprocessing.errors import ChildFailedError
    from torch.distributed.launcher.api import LaunchConfig, elastic_launch

    if "OMP_NUM_THREADS" not in os.environ:   # what torchrun does: no oversubscription
        os.environ["OMP_NUM_THREADS"] = str(max(1, (os.cpu_count() or 1) // nproc))
    # The launcher's per-rank error files go in a folder removed afterwards (by default it
    # leaves an empty torchelastic_* folder in the temporary directory every run).
    ranks_dir = tempfile.TemporaryDirectory(prefix="structpose-ranks-")
    config = LaunchConfig(min_nodes=1, max_nodes=1, nproc_per_node=nproc,
                          run_id=f"structpose-{uuid.uuid4().hex[:8]}", rdzv_backend="c10d",
                          rdzv_endpoint="localhost:0", max_restarts=0,
                          logs_specs=DefaultLogsSpecs(log_dir=ranks_dir.name))
    try:
        elastic_launch(config, sys.executable)("-m", "structpose_ros.tools.cli", "train", *argv)
    except ChildFailedError as err:
        # The launcher stops the other ranks with SIGTERM once one fails; a rank that lost its
        # peers exits with 1 after its own message. The cause is whatever else ended a rank.
        def weight(item: tuple[int, Any]) -> int:
            code = item[1].exitcode
            return 2 if code == -signal.SIGTERM else 1 if code == 1 else 0

        ranked = sorted(err.failures.items(), key=lambda item: (weight(item), item[0]))
        rank, failure = ranked[0]
        how = (f"signal {failure.signal_name()}" if failure.exitcode < 0
               else f"exit code {failure.exitcode}")
        others = sorted(r for r in range(nproc) if r != rank)
        print(f"structpose train: rank {rank} of {nproc} failed ({how}, pid {failure.pid}); "
              f"the job stopped (rank(s) {', '.join(map(str, others))} with it): continue "
              "with --resume", file=sys.stderr)
        return 1
    finally:
        ranks_dir.cleanup()
    return 0
