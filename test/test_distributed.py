"""Data-parallel training: real torchrun, real gloo process groups, 2 ranks on this CPU."""

from __future__ import annotations

import csv
import os
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import pytest
import torch
from ros_support import REPO
from tiny_scene import TINY, write_tiny_scene

from structpose_ros.model.checkpoint import load_checkpoint
from structpose_ros.training.distributed import (
    DistributedError,
    World,
    local_slice,
    world_from_env,
)

TEST_DIR = Path(__file__).parent
TINY_FLAGS = [f"--{k.replace('_', '-')}={v}" for k, v in TINY.items()]
ENV = {**os.environ, "OMP_NUM_THREADS": "1"}


@pytest.fixture(scope="module")
def scene(tmp_path_factory):
    return write_tiny_scene(tmp_path_factory.mktemp("ddp") / "scene")


def _train(*args: str, timeout: float = 300, env: dict[str, str] | None = None
           ) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "structpose_ros.tools.cli", "train", *args],
                          capture_output=True, text=True, timeout=timeout, cwd=REPO,
                          env=env or ENV)


def _own_tmpdir(tmp_path: Path) -> dict[str, str]:
    """ENV with TMPDIR a fresh folder of the test's, to see what a run leaves there."""
    (tmp_path / "tmp").mkdir()
    return {**ENV, "TMPDIR": str(tmp_path / "tmp")}


def _left_in_tmpdir(tmp_path: Path) -> list[str]:
    """What a run left in :func:`_own_tmpdir`'s folder, but torch's compile cache.

    (That one is per user and kept by design.)
    """
    return [p.name for p in (tmp_path / "tmp").iterdir()
            if not p.name.startswith("torchinductor_")]


def test_each_rank_takes_its_equal_share_of_the_global_batch():
    batch = [7, 3, 9, 1]
    assert local_slice(World(0, 2), batch) + local_slice(World(1, 2), batch) == batch
    assert local_slice(World(0, 1), batch) == batch
    with pytest.raises(DistributedError, match="does not split into 3 equal shares"):
        local_slice(World(0, 3), batch)
    assert world_from_env({"RANK": "1", "WORLD_SIZE": "2", "LOCAL_RANK": "1"}) == World(1, 2, 1)
    with pytest.raises(DistributedError, match="RANK=2 is not in"):
        world_from_env({"RANK": "2", "WORLD_SIZE": "2"})


@pytest.mark.e2e
def test_pose_stage_gradients_and_weights_after_3_steps_equal_one_process(scene, tmp_path):
    runs = {}
    for n in (1, 2):
        out = tmp_path / f"n{n}"
        out.mkdir()
        res = subprocess.run([sys.executable, "-m", "torch.distributed.run", "--standalone",
                              f"--nproc-per-node={n}", str(TEST_DIR / "ddp_worker.py"),
                              str(scene), str(out)],
                             capture_output=True, text=True, timeout=300, cwd=TEST_DIR,
                             env={**ENV, "TMPDIR": str(tmp_path)})   # torchrun's log folders
        assert res.returncode == 0, res.stdout + res.stderr
        runs[n] = [torch.load(out / f"rank{r}-of-{n}.pt", weights_only=True) for r in range(n)]
    single, (rank0, rank1) = runs[1][0], runs[2]
    assert single["grads"].keys() == rank0["grads"].keys() and len(single["grads"]) > 100
    for name, g in single["grads"].items():
        # The mean over the global batch, not the sum (2x): float32 sums taken in another
        # order differ by ~1e-5 of the largest (1.1e-5 on an AVX-512 CPU), far below that.
        assert (rank0["grads"][name] - g).abs().max() <= 1e-4 * g.abs().max() + 1e-12, name
        assert torch.equal(rank1["grads"][name], rank0["grads"][name]), name
    assert any(g.abs().max() > 0 for k, g in single["grads"].items() if "weight_net" in k)
    # Adam steps each weight by about its rate however small its gradient, so where a gradient
    # is near 0 float32 rounding can turn a step: 0.03 % of the weights by up to 2.3e-5 on an
    # AVX-512 CPU, none on an AVX2 one; a rank that trained apart would move most of them.
    turned = sum(int(((rank0["weights"][k] - w).abs() > 2e-6).sum())
                 for k, w in single["weights"].items())
    assert turned <= 3e-3 * sum(w.numel() for w in single["weights"].values()), turned
    for name in single["weights"]:
        assert torch.equal(rank1["weights"][name], rank0["weights"][name]), name


def _steps(csv_path: Path) -> list[dict[str, str]]:
    with open(csv_path, newline="") as f:
        return list(csv.DictReader(f))


@pytest.mark.e2e
def test_a_time_budgeted_two_process_run_ends_both_ranks_at_the_same_step(scene, tmp_path):
    out = tmp_path / "run"
    res = _train(str(scene), str(out), "--profile=cpu", *TINY_FLAGS, "--nproc=2",
                 "--stage1-epochs=10000", "--stage1-time-budget-s=4", "--stage2-epochs=0",
                 "--no-progress", env=_own_tmpdir(tmp_path))
    assert res.returncode == 0, res.stdout + res.stderr
    assert _left_in_tmpdir(tmp_path) == []   # the launcher's folders are removed
    assert "data-parallel: 2 ranks (gloo), global batch 2 (1 per rank)" in res.stdout
    assert "stage 1: time budget of 4 s reached" in res.stdout
    line = next(ln for ln in res.stdout.splitlines() if "stage 1: all 2 ranks ran" in ln)
    steps = int(line.split("ran ")[1].split(" step")[0])
    rows = [r for r in _steps(out / "steps.csv") if r["stage"] == "1"]
    assert steps == len(rows) == int(rows[-1]["step"]) and steps > 3
    assert res.stdout.count("configuration:") == 1   # rank 0 alone logs
    assert (out / "model.pt").is_file()


def _descendants(pid: int) -> list[int]:
    children: dict[int, list[int]] = {}
    for stat in Path("/proc").glob("[0-9]*/stat"):
        try:
            fields = stat.read_text().rsplit(")", 1)[1].split()
        except OSError:
            continue
        children.setdefault(int(fields[1]), []).append(int(stat.parent.name))
    found, todo = [], [pid]
    while todo:
        for child in children.get(todo.pop(), []):
            found.append(child)
            todo.append(child)
    return found


def _rank_pid(launcher: int, rank: int) -> int | None:
    for pid in _descendants(launcher):
        try:
            env = Path(f"/proc/{pid}/environ").read_bytes().split(b"\0")
        except OSError:
            continue
        if f"RANK={rank}".encode() in env and b"WORLD_SIZE=2" in env:
            return pid
    return None


@pytest.mark.e2e
def test_a_killed_rank_fails_the_job_within_60_s_and_resume_then_works(scene, tmp_path):
    out = tmp_path / "run"
    args = [str(scene), str(out), "--profile=cpu", *TINY_FLAGS, "--stage1-epochs=10000",
            "--stage1-time-budget-s=12", "--stage2-epochs=1", "--keep-checkpoints=1",
            "--no-progress"]
    job = subprocess.Popen([sys.executable, "-m", "structpose_ros.tools.cli", "train", *args,
                            "--nproc", "2"], stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                           text=True, cwd=REPO, env=_own_tmpdir(tmp_path))
    deadline = time.monotonic() + 120
    while not list((out / "checkpoints").glob("stage1-*.pt")):
        assert job.poll() is None and time.monotonic() < deadline, job.communicate()
        time.sleep(0.2)
    victim = _rank_pid(job.pid, 1)
    assert victim is not None
    os.kill(victim, signal.SIGKILL)
    killed = time.monotonic()
    _, err = job.communicate(timeout=90)
    assert time.monotonic() - killed < 60
    assert job.returncode == 1, err
    assert "structpose train: rank 1 of 2 failed (signal SIGKILL" in err
    assert "rank 0 of 2 failed" not in err
    assert "continue with --resume" in err
    assert _left_in_tmpdir(tmp_path) == []   # removed after a failed rank too
    # Resume on another rank count (one process) from rank 0's last checkpoint.
    res = _train(*args, "--resume")
    assert res.returncode == 0, res.stdout + res.stderr
    assert "resuming from" in res.stdout
    summary = load_checkpoint(out / "model.pt").extra["training_summary"]
    assert summary["epochs"]["2"] == 1


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


@pytest.mark.e2e
def test_two_torchrun_nodes_on_loopback_train_one_model(scene, tmp_path):
    out = tmp_path / "run"
    port = _free_port()
    nodes = [subprocess.Popen(
        [sys.executable, "-m", "torch.distributed.run", "--nnodes=2", "--nproc-per-node=1",
         "--rdzv-backend=c10d", f"--rdzv-endpoint=127.0.0.1:{port}", "--rdzv-id=loopback",
         "--max-restarts=0", "-m", "structpose_ros.tools.cli", "train", str(scene), str(out),
         "--profile=cpu", *TINY_FLAGS, "--stage1-epochs=2", "--stage2-epochs=1",
         "--no-progress"],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=REPO,
        env={**ENV, "TMPDIR": str(tmp_path)})   # torchrun's log folders
        for _ in range(2)]
    results = [node.communicate(timeout=300) for node in nodes]
    for node, (stdout, stderr) in zip(nodes, results):
        assert node.returncode == 0, stdout + stderr
    logs = "".join(stdout for stdout, _ in results)
    assert logs.count("data-parallel: 2 ranks (gloo)") == 1
    assert "stage 2: all 2 ranks ran 3 step(s)" in logs
    assert load_checkpoint(out / "model.pt").extra["training_summary"]["epochs"] == {"1": 2,
                                                                                   "2": 1}
