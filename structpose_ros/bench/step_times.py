"""``structpose bench mapping --step-times``: what one geometry step costs under each lever.

Times stage-1 optimiser steps (forward, the geometry loss, backward, Adam) of the cpu
profile's network at its input size and batch, in the precision training takes on this
machine (``precision: auto``: bfloat16 autocast on a CPU with bf16 units, else float32),
on random images and targets (the time of a step does not depend on the values), under
the levers that change the cost of a step but not what it computes, or only which pixels
it sees:

* ``baseline``: the trainer's step, contiguous tensors;
* ``channels-last``: network and images in channels-last memory format;
* ``torch.compile``: the stage-1 forward compiled (inductor; compile time reported apart);
* ``freeze stem+layer1`` / ``freeze to layer2``: those trunk layers without gradients (what
  a step would cost once they are frozen; whether freezing keeps the accuracy is
  ``bench mapping``'s question);
* ``crop WxH``: the step on crops (``stage1_crop_width`` / ``_height``).

Variants run interleaved in rounds (each round times every variant once), so that a shared
machine's drift hits them alike; the table gives median milliseconds per step and the ratio
to the baseline of the same rounds.
"""

from __future__ import annotations

import statistics
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

#: Trunk modules a freezing variant takes out of the gradient.
FREEZE = {"freeze stem+layer1": ("stem", "layer1"),
          "freeze to layer2": ("stem", "layer1", "layer2")}
#: The crop of the crop variant, input pixels (w, h).
CROP_PX = (80, 64)


@dataclass
class Variant:
    """One way of running a step.

    ``step`` is None where the variant is not available (``note`` says why); ``net`` is the
    network it trains.
    """

    name: str
    step: Callable[[], None] | None
    note: str = ""
    net: Any = None


def _batch(width: int, height: int, batch: int, generator: Any) -> dict[str, Any]:
    import torch

    def grid(stride: int, channels: int) -> torch.Tensor:
        return torch.rand(batch, channels, -(-height // stride), -(-width // stride),
                          generator=generator)

    return {"image": torch.rand(batch, 3, height, width, generator=generator),
            "scene8": grid(8, 3), "prox8": grid(8, 1), "prox16": grid(16, 1),
            "inside8": grid(8, 1) >= 0, "inside16": grid(16, 1) >= 0,
            "valid8": grid(8, 1) > 0.1, "valid16": grid(16, 1) > 0.1}


def _variant(name: str, width: int, height: int, batch_size: int, seed: int,
             channels_last: bool = False, compiled: bool = False,
             frozen: tuple[str, ...] = (), crop: tuple[int, int] | None = None,
             precision: str = "float32") -> Variant:
    import torch

    from structpose_ros.model.config import ModelConfig
    from structpose_ros.model.network import StructPoseNet
    from structpose_ros.model.precision import autocast
    from structpose_ros.training.losses import geometry_loss

    torch.manual_seed(seed)
    net = StructPoseNet(ModelConfig(input_width=width, input_height=height))
    net.set_scene_statistics([0.0, 0.0, 0.0], 2.0)
    net.train()
    for module in frozen:
        for p in getattr(net, module).parameters():
            p.requires_grad_(False)
    opt = torch.optim.Adam([p for p in net.parameters() if p.requires_grad], lr=1e-4)
    w, h = crop or (width, height)
    batch = _batch(w, h, batch_size, torch.Generator().manual_seed(seed))
    if channels_last:
        net = net.to(memory_format=torch.channels_last)
        batch["image"] = batch["image"].contiguous(memory_format=torch.channels_last)

    run = torch.compile(net.maps) if compiled else net.maps

    def step() -> None:
        with autocast(precision, torch.device("cpu")):
            scene, prox, prox_half = run(batch["image"])
        loss = geometry_loss(scene.float(), prox.float(), prox_half.float(), batch)
        opt.zero_grad(set_to_none=True)
        loss.total.backward()
        opt.step()

    return Variant(name, step, net=net)


def variants(width: int, height: int, batch_size: int, seed: int = 0,
             compile_step: bool = True, precision: str = "float32") -> list[Variant]:
    """Every variant at ``width`` x ``height`` and ``batch_size``, in ``precision``.

    ``compile_step``: try torch.compile (a minute or more of compiling).
    """
    out = [_variant("baseline", width, height, batch_size, seed, precision=precision),
           _variant("channels-last", width, height, batch_size, seed, channels_last=True,
                    precision=precision)]
    t0 = time.perf_counter()
    try:
        if not compile_step:
            raise RuntimeError("not asked for")
        compiled = _variant("torch.compile", width, height, batch_size, seed, compiled=True,
                            precision=precision)
        assert compiled.step is not None
        compiled.step()                         # compiles forward and backward
        compiled.note = f"compiled in {time.perf_counter() - t0:.0f} s"
    except Exception as err:   # noqa: BLE001 - any compiler failure is a result to print
        compiled = Variant("torch.compile", None,
                           f"not available: {type(err).__name__}: {str(err).splitlines()[0]}"
                           if str(err) else f"not available: {type(err).__name__}")
    out.append(compiled)
    out += [_variant(name, width, height, batch_size, seed, frozen=modules,
                     precision=precision) for name, modules in FREEZE.items()]
    if CROP_PX[0] <= width and CROP_PX[1] <= height:
        out.append(_variant(f"crop {CROP_PX[0]}x{CROP_PX[1]}", width, height, batch_size,
                            seed, crop=CROP_PX, precision=precision))
    return out


def time_variants(found: list[Variant], rounds: int, steps: int, warmup: int = 2
                  ) -> dict[str, list[float]]:
    """Seconds per step of each runnable variant: ``rounds`` x ``steps`` after ``warmup``."""
    for v in found:
        for _ in range(warmup):
            if v.step is not None:
                v.step()
    times: dict[str, list[float]] = {v.name: [] for v in found if v.step}
    for _ in range(rounds):
        for v in found:
            if v.step is None:
                continue
            for _ in range(steps):
                t0 = time.perf_counter()
                v.step()
                times[v.name].append(time.perf_counter() - t0)
    return times


def table(found: list[Variant], times: dict[str, list[float]], batch_size: int) -> str:
    """Median ms per step, frames/s and the ratio to the baseline, one line per variant."""
    base = statistics.median(times["baseline"])
    lines = [f"{'variant':<22} {'ms/step':>8} {'frames/s':>8} {'vs baseline':>11}"]
    for v in found:
        if v.name not in times:
            lines.append(f"{v.name:<22} {'-':>8} {'-':>8} {'-':>11}  {v.note}")
            continue
        med = statistics.median(times[v.name])
        lines.append(f"{v.name:<22} {1000 * med:>8.1f} {batch_size / med:>8.1f} "
                     f"{base / med:>10.2f}x  {v.note}".rstrip())
    return "\n".join(lines)


def run(rounds: int = 3, steps: int = 4) -> int:
    """Print the step times of the cpu profile's geometry stage under every variant."""
    import torch

    from structpose_ros.bench.latency import cpu_line
    from structpose_ros.model.precision import resolve_precision
    from structpose_ros.training.config import build_config

    cfg = build_config("cpu", None)
    width, height = cfg.input_size
    precision, why = resolve_precision(cfg.precision, torch.device("cpu"))
    print(f"structpose bench mapping --step-times: geometry steps of the cpu profile "
          f"({width}x{height}, batch {cfg.batch_size}, {precision}: {why}), {rounds} rounds x "
          f"{steps} steps per variant\n{cpu_line()}; torch {torch.__version__}, "
          f"{torch.get_num_threads()} threads", flush=True)
    found = variants(width, height, cfg.batch_size, precision=precision)
    times = time_variants(found, rounds, steps)
    print(table(found, times, cfg.batch_size))
    return 0
