"""``structpose bench latency``: per-stage inference latency, eager vs channels-last.

Runs a randomly initialised network (latency does not depend on the weights) at each input
size, times every stage of one forward pass with ``time.perf_counter`` and prints medians in
milliseconds with the ratio eager / fast. Both paths run in the same process, interleaved per
size, so the ratio is meaningful on a shared, noisy machine.
"""

from __future__ import annotations

import os
import statistics
import time
from dataclasses import dataclass
from typing import TYPE_CHECKING

if TYPE_CHECKING:
    import torch

    from structpose_ros.model.network import StructPoseNet

STAGES = ("encoder", "decoder", "heads", "weighting", "kabsch", "total")
SIZES = ((640, 480), (320, 240), (160, 120))


@dataclass(frozen=True)
class LatencyOptions:
    """What to time: ``repeats`` timed runs after ``warmup`` per size (width, height) and path."""

    repeats: int = 10
    warmup: int = 2
    sizes: tuple[tuple[int, int], ...] = SIZES
    device: str = "cpu"
    threads: int = 0  # torch threads; 0: all cores


def _time_stages(net: StructPoseNet, image: torch.Tensor, K: torch.Tensor, repeats: int,
                 warmup: int) -> dict[str, float]:
    import torch

    from structpose_ros.model.network import (
        NetworkOutput,
        align,
        camera_rays,
        proximity_to_depth,
    )

    sync = torch.cuda.synchronize if image.is_cuda else (lambda: None)
    samples: dict[str, list[float]] = {s: [] for s in STAGES}
    with torch.inference_mode():
        for i in range(warmup + repeats):
            t = [time.perf_counter()]
            l2, l3, l4 = net.encode(image)
            sync()
            t.append(time.perf_counter())
            d16, d8 = net.decode(l2, l3, l4)
            sync()
            t.append(time.perf_counter())
            scene_c, prox, prox_half = net.heads(l2, d16, d8)
            sync()
            t.append(time.perf_counter())
            depth = proximity_to_depth(prox, net.mean_depth)
            cam = depth * camera_rays(depth.shape[-2], depth.shape[-1], K)
            weights = net.weigh(scene_c, cam)
            sync()
            t.append(time.perf_counter())
            out = NetworkOutput(scene_c + net.scene_mean.view(1, 3, 1, 1), prox, prox_half,
                                depth, cam, weights)
            align(out)
            sync()
            t.append(time.perf_counter())
            if i >= warmup:
                for k, stage in enumerate(STAGES[:-1]):
                    samples[stage].append(t[k + 1] - t[k])
                samples["total"].append(t[-1] - t[0])
    return {s: statistics.median(v) * 1e3 for s, v in samples.items()}


def run(args: LatencyOptions) -> int:
    """Print the latency table."""
    import torch

    from structpose_ros.model.config import ModelConfig
    from structpose_ros.model.network import StructPoseNet
    from structpose_ros.model.relocalizer import select_device

    if args.threads:
        torch.set_num_threads(args.threads)
    device = select_device(args.device, log=print)
    torch.manual_seed(0)
    print(f"torch {torch.__version__}, {torch.get_num_threads()} threads, "
          f"OMP_WAIT_POLICY={os.environ.get('OMP_WAIT_POLICY')}, {args.repeats} runs, "
          "median ms per stage")
    header = f"{'size':>9} {'path':<13}" + "".join(f"{s:>10}" for s in STAGES)
    print(header)
    print("-" * len(header))
    for w, h in args.sizes:
        net = StructPoseNet(ModelConfig(input_width=w, input_height=h)).eval().to(device)
        image = torch.rand(1, 3, h, w, device=device)
        f = 525.0 * w / 640
        K = torch.tensor([[[f, 0, (w - 1) / 2], [0, f, (h - 1) / 2], [0, 0, 1]]], device=device)
        eager = _time_stages(net, image, K, args.repeats, args.warmup)
        net_cl = net.to(memory_format=torch.channels_last)
        fast = _time_stages(net_cl, image.contiguous(memory_format=torch.channels_last), K,
                            args.repeats, args.warmup)
        for name, row in (("eager", eager), ("channels_last", fast)):
            print(f"{f'{w}x{h}':>9} {name:<13}" + "".join(f"{row[s]:>10.1f}" for s in STAGES))
        print(f"{'':>9} {'ratio e/cl':<13}" + "".join(f"{eager[s] / fast[s]:>10.2f}"
                                                    for s in STAGES))
    return 0
