"""``structpose bench gpu``: inference and training speed on one GPU, in one command.

Made for a bare GPU machine: it needs torch, numpy and OpenCV only (no torchvision, PyYAML,
rclpy or mcap) and runs from the source tree, e.g.::

    python -m structpose_ros.tools.cli bench gpu            # about 1-2 minutes on an H100

1. Inference at 640x480, batch 1 (the node's case): median and p90 milliseconds of the
   network and of network + pose solver, per backend: float32, float32 channels-last,
   bfloat16 and float16 autocast, and float32 replayed from a CUDA graph; then throughput
   (frames/s) at batch ``--batch``.
2. Training at the paper profile's size and batch: stage-1 steps (forward, L_geom, backward,
   Adam) per second in float32, bfloat16 autocast and float16 autocast with gradient
   scaling; frames/s, and the projected time to map a site of 1000 frames with the paper's
   50 + 10 epochs (the pose stage counted at the geometry stage's rate: an estimate).

Random weights and inputs: speed does not depend on them. Rows a device cannot run are
printed as skipped, with the reason. ``--device cpu --quick`` (160x120, two repeats) is the
form the test suite runs.
"""

from __future__ import annotations

import statistics
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import torch

from structpose_ros.model.config import ModelConfig
from structpose_ros.model.network import NetworkOutput, StructPoseNet, align
from structpose_ros.model.precision import autocast

#: Sites of this many frames are what the projected mapping time is for.
SITE_FRAMES = 1000


@dataclass(frozen=True)
class GpuBenchOptions:
    """What to run (see the module docstring)."""

    device: str = "cuda"
    quick: bool = False
    repeats: int = 30
    batch: int = 8
    train_steps: int = 15


def _sync(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize(device)


def _median_p90(samples: list[float]) -> tuple[float, float]:
    s = sorted(samples)
    return statistics.median(s), s[min(len(s) - 1, int(0.9 * len(s)))]


def _timed(fn: Callable[[], Any], device: torch.device, repeats: int, warmup: int = 3
           ) -> list[float]:
    """Milliseconds of ``repeats`` calls of ``fn`` after ``warmup`` calls."""
    out = []
    for i in range(warmup + repeats):
        _sync(device)
        t0 = time.perf_counter()
        fn()
        _sync(device)
        if i >= warmup:
            out.append((time.perf_counter() - t0) * 1e3)
    return out


def _inputs(batch: int, size: tuple[int, int], device: torch.device
            ) -> tuple[torch.Tensor, torch.Tensor]:
    w, h = size
    f = 525.0 * w / 640
    K = torch.tensor([[f, 0, (w - 1) / 2], [0, f, (h - 1) / 2], [0, 0, 1]], device=device)
    return torch.rand(batch, 3, h, w, device=device), K.expand(batch, 3, 3).contiguous()


def _bf16_skip(device: torch.device) -> str:
    """Why bfloat16 is not timed on ``device`` ("" when it is)."""
    from structpose_ros.model.precision import BF16_FLAGS, cpu_flags

    if device.type == "cuda":
        return "" if torch.cuda.is_bf16_supported() else "no bf16 on this GPU"
    if not any(f in cpu_flags() for f in BF16_FLAGS):
        return f"the CPU has none of {', '.join(BF16_FLAGS)} (emulated bf16 is many times " \
               "slower; see structpose bench latency)"
    return ""


def _backends(device: torch.device) -> list[tuple[str, str, str]]:
    """(name, precision, why skipped or "") of the inference backends."""
    cuda = device.type == "cuda"
    return [("float32", "float32", ""), ("float32 channels_last", "float32", ""),
            ("bfloat16 autocast", "bfloat16", _bf16_skip(device)),
            ("float16 autocast", "float16", "" if cuda else "CUDA only"),
            ("float32 CUDA graph", "float32", "" if cuda else "CUDA only")]


def _cuda_graph(net: StructPoseNet, image: torch.Tensor, K: torch.Tensor
                ) -> Callable[[], NetworkOutput]:
    """The network captured once as a CUDA graph; the callable replays it on ``image``."""
    stream = torch.cuda.Stream()
    stream.wait_stream(torch.cuda.current_stream())
    with torch.cuda.stream(stream):
        for _ in range(3):
            net.network(image, K)
    torch.cuda.current_stream().wait_stream(stream)
    graph = torch.cuda.CUDAGraph()
    with torch.cuda.graph(graph):
        static = net.network(image, K)

    def replay() -> NetworkOutput:
        graph.replay()
        return static
    return replay


def inference_rows(opts: GpuBenchOptions, device: torch.device, size: tuple[int, int]
                   ) -> list[str]:
    """Lines of the inference table."""
    torch.manual_seed(0)
    net = StructPoseNet(ModelConfig(input_width=size[0], input_height=size[1])).eval()
    net = net.to(device)
    image, K = _inputs(1, size, device)
    images, Ks = _inputs(opts.batch, size, device)
    lines = [f"inference, {size[0]}x{size[1]}, batch 1 (ms: median / p90) and batch "
             f"{opts.batch} (frames/s)",
             f"  {'backend':<24}{'network':>16}{'network+solver':>18}{'frames/s':>12}"]
    with torch.inference_mode():
        for name, precision, skip in _backends(device):
            if skip:
                lines.append(f"  {name:<24}  skipped: {skip}")
                continue
            model, x, xs = net, image, images
            if "channels_last" in name or "CUDA graph" in name:
                model = net.to(memory_format=torch.channels_last)
                x = image.contiguous(memory_format=torch.channels_last)
                xs = images.contiguous(memory_format=torch.channels_last)
            if "CUDA graph" in name:
                forward = _cuda_graph(model, x, K)
            else:
                def forward(model: StructPoseNet = model, x: torch.Tensor = x,
                            precision: str = precision) -> NetworkOutput:
                    with autocast(precision, device):
                        return model.network(x, K)
            net_ms = _timed(forward, device, opts.repeats)

            def solved(forward: Callable[[], NetworkOutput] = forward) -> None:
                align(forward().float())
            total_ms = _timed(solved, device, opts.repeats)

            def batched(model: StructPoseNet = model, xs: torch.Tensor = xs,
                        precision: str = precision) -> None:
                with autocast(precision, device):
                    out = model.network(xs, Ks)
                align(out.float())
            batch_ms = _timed(batched, device, max(opts.repeats // 3, 2))
            fps = opts.batch / (statistics.median(batch_ms) / 1e3)
            (n50, n90), (t50, t90) = _median_p90(net_ms), _median_p90(total_ms)
            lines.append(f"  {name:<24}{n50:>8.2f} / {n90:<6.2f}{t50:>10.2f} / {t90:<6.2f}"
                         f"{fps:>12.1f}")
            net = net.to(memory_format=torch.contiguous_format)
    return lines


def _geometry_batch(batch: int, size: tuple[int, int], device: torch.device
                    ) -> dict[str, torch.Tensor]:
    """Random stage-1 targets of the shapes the trainer feeds (all cells inside and valid)."""
    w, h = size
    h8, w8, h16, w16 = h // 8, w // 8, -(-h // 16), -(-w // 16)
    ones8 = torch.ones(batch, 1, h8, w8, dtype=torch.bool, device=device)
    ones16 = torch.ones(batch, 1, h16, w16, dtype=torch.bool, device=device)
    return {"scene8": torch.randn(batch, 3, h8, w8, device=device),
            "prox8": torch.rand(batch, 1, h8, w8, device=device),
            "prox16": torch.rand(batch, 1, h16, w16, device=device),
            "inside8": ones8, "valid8": ones8, "inside16": ones16, "valid16": ones16}


def training_rows(opts: GpuBenchOptions, device: torch.device, size: tuple[int, int],
                  batch: int, epochs: int) -> list[str]:
    """Lines of the training table (stage-1 steps per second per precision)."""
    from structpose_ros.training.losses import geometry_loss

    cuda = device.type == "cuda"
    rows = [("float32", "float32", ""), ("bfloat16 autocast", "bfloat16", _bf16_skip(device)),
            ("float16 autocast + GradScaler", "float16", "" if cuda else "CUDA only")]
    lines = [f"training (stage-1 steps), {size[0]}x{size[1]}, batch {batch}; projected time "
             f"to map {SITE_FRAMES} frames with {epochs} epochs",
             f"  {'precision':<32}{'steps/s':>10}{'frames/s':>10}{'map 1000 frames':>18}"]
    targets = _geometry_batch(batch, size, device)
    images, K = _inputs(batch, size, device)
    images = images.contiguous(memory_format=torch.channels_last)
    for name, precision, skip in rows:
        if skip:
            lines.append(f"  {name:<32}  skipped: {skip}")
            continue
        torch.manual_seed(0)
        net = StructPoseNet(ModelConfig(input_width=size[0], input_height=size[1]))
        net = net.to(device).to(memory_format=torch.channels_last).train()
        optimiser = torch.optim.Adam(net.parameters(), lr=1e-4)
        scaler = torch.amp.GradScaler(device.type, enabled=precision == "float16")

        def step(net: StructPoseNet = net, optimiser: Any = optimiser, scaler: Any = scaler,
                 precision: str = precision) -> None:
            optimiser.zero_grad(set_to_none=True)
            with autocast(precision, device):
                out = net.network(images, K)
                loss = geometry_loss(out.scene_coords - net.scene_mean.view(1, 3, 1, 1),
                                     out.proximity, out.proximity_half, targets).total
            scaler.scale(loss.float()).backward()
            scaler.step(optimiser)
            scaler.update()
        ms = _timed(step, device, opts.train_steps, warmup=2)
        steps = 1e3 / statistics.median(ms)
        hours = SITE_FRAMES * epochs / (steps * batch) / 3600
        lines.append(f"  {name:<32}{steps:>10.2f}{steps * batch:>10.1f}{hours:>15.2f} h")
    return lines


def device_line(device: torch.device) -> str:
    """What runs the benchmark."""
    from structpose_ros.bench.latency import cpu_line

    text = f"torch {torch.__version__}; device {device}"
    if device.type == "cuda":
        p = torch.cuda.get_device_properties(device)
        text += (f": {p.name}, {p.total_memory / 2**30:.0f} GiB, compute capability "
                 f"{p.major}.{p.minor}, bf16 {torch.cuda.is_bf16_supported()}, CUDA "
                 f"{torch.version.cuda}")
    return text + "\n" + cpu_line()


def run(opts: GpuBenchOptions) -> int:
    """Print both tables."""
    from structpose_ros.model.relocalizer import select_device
    from structpose_ros.training.config import TrainConfig

    t0 = time.monotonic()
    device = select_device(opts.device, log=lambda _m: None)
    if opts.quick:
        opts = GpuBenchOptions(opts.device, True, repeats=2, batch=2, train_steps=1)
    paper = TrainConfig()  # the paper profile: the defaults
    size = (160, 120) if opts.quick else paper.input_size
    batch = 2 if opts.quick else paper.batch_size
    print(device_line(device), flush=True)
    for line in inference_rows(opts, device, size):
        print(line, flush=True)
    for line in training_rows(opts, device, size, batch,
                              paper.stage1_epochs + paper.stage2_epochs):
        print(line, flush=True)
    print(f"total {time.monotonic() - t0:.0f} s")
    return 0


__all__ = ["GpuBenchOptions", "device_line", "inference_rows", "run", "training_rows"]
