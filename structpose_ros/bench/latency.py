"""``structpose bench latency``: per-stage inference latency per path and precision.

Runs a randomly initialised network (latency does not depend on the weights) at each input
size, times every stage of one forward pass with ``time.perf_counter`` and prints medians in
milliseconds: float32 eager, float32 channels-last (the runtime path), channels-last under
each other precision's autocast (:mod:`structpose_ros.model.precision`) and int8
(:mod:`structpose_ros.model.quantize`), with ratios to float32 channels-last. All run in
the same process, interleaved per size, so the ratios mean something on a shared, noisy
machine. The CPU's model and ISA flags are printed first. With several ``--trunks``
(``ModelConfig.trunk``) each size is timed on each, and every trunk after the first gets a
line of ratios to the first trunk's same path.

With ``--checkpoint`` (and ``--scene``, a scene folder with a test split) it also runs the
trained model at its own input size on up to ``--frames`` test frames in each precision and
prints the pose agreement with float32 (median and max position / rotation difference) and
the change in median error, where each precision's predict time goes (resize, network,
solver, confidence figures, the rest), and the claim that the fastest predicts in at most
:data:`PREDICT_TARGET_MS` (PASS/FAIL; the mean over the frames after ``--warmup`` untimed
predicts). A map set file for ``--checkpoint``
(:mod:`structpose_ros.pipeline.map_set`) gives instead the cost of its maps: the median
predict time on those frames with the first 1, 2, ... maps answering, and the resident
memory each map adds as it loads.
"""

from __future__ import annotations

import math
import os
import statistics
import time
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    import torch

    from structpose_ros.model.network import StructPoseNet
    from structpose_ros.model.relocalizer import Relocalizer

STAGES = ("encoder", "decoder", "heads", "weighting", "kabsch", "total")
#: The predict time the 160x120 model should reach on a 640x480 image (issue 21).
PREDICT_TARGET_MS = 20.0
#: Where ``Relocalizer.predict``'s time goes: stage -> (owner, attribute) timed.
PREDICT_STAGES = {"resize": ("model", "prepare"), "network": ("model", "network_outputs"),
                  "solver": ("module", "align"), "confidence": ("module", "confidence_features")}
SIZES = ((640, 480), (320, 240), (160, 120))


@dataclass(frozen=True)
class LatencyOptions:
    """What to time: ``repeats`` timed runs after ``warmup`` per size (width, height) and path."""

    repeats: int = 10
    warmup: int = 2
    sizes: tuple[tuple[int, int], ...] = SIZES
    device: str = "cpu"
    threads: int = 0  # torch threads; 0: all cores
    precisions: tuple[str, ...] = ("float32", "bfloat16", "int8")
    checkpoint: str = ""
    scene: str = ""
    frames: int = 50
    trunks: tuple[str, ...] = ("resnet34",)


def _time_stages(net: StructPoseNet, image: torch.Tensor, K: torch.Tensor, repeats: int,
                 warmup: int, precision: str = "float32") -> dict[str, float]:
    import torch

    from structpose_ros.model.network import (
        NetworkOutput,
        align,
        camera_rays,
        proximity_to_depth,
    )
    from structpose_ros.model.precision import autocast

    sync = torch.cuda.synchronize if image.is_cuda else (lambda: None)
    samples: dict[str, list[float]] = {s: [] for s in STAGES}
    with torch.inference_mode(), autocast(precision, image.device):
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
                                depth, cam, weights).float()
            align(out)
            sync()
            t.append(time.perf_counter())
            if i >= warmup:
                for k, stage in enumerate(STAGES[:-1]):
                    samples[stage].append(t[k + 1] - t[k])
                samples["total"].append(t[-1] - t[0])
    return {s: statistics.median(v) * 1e3 for s, v in samples.items()}


def _time_int8(net: StructPoseNet, image: torch.Tensor, K: torch.Tensor, repeats: int,
               warmup: int) -> dict[str, float]:
    """Like :func:`_time_stages` for int8.

    The quantised image part (trunk, decoder, heads) is one graph, timed under ``encoder``;
    ``decoder`` and ``heads`` are NaN. Calibrated on two random images (latency does not
    depend on the ranges).
    """
    import torch

    from structpose_ros.model.network import align
    from structpose_ros.model.quantize import QuantisedMaps, calibrate

    maps = QuantisedMaps(net, calibrate(net, [(torch.rand_like(image), K) for _ in range(2)]))
    samples: dict[str, list[float]] = {s: [] for s in ("encoder", "weighting", "kabsch")}
    with torch.inference_mode():
        for i in range(warmup + repeats):
            t0 = time.perf_counter()
            scene_c, prox, prox_half = maps(image)
            t1 = time.perf_counter()
            out = net.from_maps(scene_c, prox, prox_half, K, weight_net=maps.weight_net)
            t2 = time.perf_counter()
            align(out)
            t3 = time.perf_counter()
            if i >= warmup:
                for stage, dt in zip(samples, (t1 - t0, t2 - t1, t3 - t2)):
                    samples[stage].append(dt)
    row = {s: statistics.median(v) * 1e3 for s, v in samples.items()}
    row.update(decoder=math.nan, heads=math.nan, total=sum(row.values()))
    return row


def _ratios(base: dict[str, float], row: dict[str, float]) -> str:
    """``base / row`` per stage ('-' where a stage is not timed on its own)."""
    return "".join(f"{'-':>10}" if math.isnan(row[s]) or math.isnan(base[s])
                   else f"{base[s] / row[s]:>10.2f}" for s in STAGES)


def _cell(value: float) -> str:
    return f"{'-':>10}" if math.isnan(value) else f"{value:>10.1f}"


def cpu_line() -> str:
    """The CPU's model name and the ISA flags that matter for reduced precision."""
    from structpose_ros.model.precision import BF16_FLAGS, ISA_FLAGS, cpu_flags, cpu_model_name

    flags, name = cpu_flags(), cpu_model_name()
    have = [f for f in ISA_FLAGS if f in flags]
    units = "yes" if any(f in flags for f in BF16_FLAGS) else "no"
    return f"CPU: {name}; flags: {' '.join(have) or 'none of ' + ' '.join(ISA_FLAGS)}; " \
           f"bf16 units: {units}"


def _time_paths(net: StructPoseNet, args: LatencyOptions, others: list[str]
                ) -> dict[str, dict[str, float]]:
    """Every path's stage times (ms) for ``net`` (eval, on its device) at its input size."""
    import torch

    w, h = net.config.input_size
    device = net.pixel_mean.device
    image = torch.rand(1, 3, h, w, device=device)
    f = 525.0 * w / 640
    K = torch.tensor([[[f, 0, (w - 1) / 2], [0, f, (h - 1) / 2], [0, 0, 1]]], device=device)
    eager = _time_stages(net, image, K, args.repeats, args.warmup)
    net_cl = net.to(memory_format=torch.channels_last)
    image_cl = image.contiguous(memory_format=torch.channels_last)
    rows = {"float32 eager": eager,
            "float32 channels_last": _time_stages(net_cl, image_cl, K, args.repeats,
                                                  args.warmup)}
    for p in others:
        if p == "int8":
            rows["int8 (one graph)"] = _time_int8(net, image, K, args.repeats, args.warmup)
        else:
            rows[f"{p} channels_last"] = _time_stages(net_cl, image_cl, K, args.repeats,
                                                      args.warmup, p)
    return rows


def run(args: LatencyOptions) -> int:
    """Print the latency table (and the pose agreement with ``checkpoint``)."""
    import torch

    from structpose_ros.model.config import ModelConfig
    from structpose_ros.model.network import StructPoseNet
    from structpose_ros.model.precision import PRECISIONS, PrecisionError, resolve_precision
    from structpose_ros.model.relocalizer import select_device

    if args.threads:
        torch.set_num_threads(args.threads)
    device = select_device(args.device, log=print)
    precisions, skipped = [], []
    for p in args.precisions:
        try:
            precisions.append(resolve_precision(p, device)[0])
        except PrecisionError as err:
            if p not in PRECISIONS:
                raise
            skipped.append(f"{p} not timed: {err}")
    others = [p for p in dict.fromkeys(precisions) if p != "float32"]
    torch.manual_seed(0)
    print(cpu_line())
    print("\n".join(skipped) if skipped else "", end="\n" if skipped else "")
    print(f"torch {torch.__version__}, {torch.get_num_threads()} threads, "
          f"OMP_WAIT_POLICY={os.environ.get('OMP_WAIT_POLICY')}, {args.repeats} runs, "
          "median ms per stage; ratio = float32 channels-last / this row")
    col = 9 if len(args.trunks) == 1 else 18   # the size (and trunk) column
    header = f"{'size':>{col}} {'path':<22}" + "".join(f"{s:>10}" for s in STAGES)
    print(header)
    print("-" * len(header))
    first: dict[str, dict[str, float]] = {}
    for (w, h), trunk in ((size, t) for size in args.sizes for t in args.trunks):
        rows = _time_paths(StructPoseNet(ModelConfig(input_width=w, input_height=h,
                                                     trunk=trunk)).eval().to(device),
                           args, others)
        if trunk == args.trunks[0]:
            first = rows
        base = rows["float32 channels_last"]
        label = f"{w}x{h}" if len(args.trunks) == 1 else f"{w}x{h} {trunk}"
        for name, row in rows.items():
            print(f"{label:>{col}} {name:<22}" + "".join(_cell(row[s]) for s in STAGES))
            if name != "float32 channels_last":
                print(f"{'':>{col}} {'  ratio':<22}" + _ratios(base, row))
            if trunk != args.trunks[0]:
                print(f"{'':>{col}} {f'  vs {args.trunks[0]}':<22}" + _ratios(first[name], row))
    if args.checkpoint:
        from structpose_ros.pipeline.config import is_map_set

        print(map_set_table(args) if is_map_set(args.checkpoint)
              else agreement_table(args, others))
    return 0


def map_set_table(args: LatencyOptions) -> str:
    """The map set's predict time with 1..N answering maps and the memory of each, as text."""
    from pathlib import Path

    from structpose_ros.core.environment import resident_bytes
    from structpose_ros.model.relocalizer import Relocalizer
    from structpose_ros.pipeline.map_set import MapSet
    from structpose_ros.training.sources import FrameSource, SourceConfig

    source = FrameSource(args.scene, SourceConfig(split="test", max_frames=args.frames))
    frames = [source.get(i) for i in range(len(source))]
    added: list[float] = []

    def load(path: Path) -> Relocalizer:
        before = resident_bytes()
        model = Relocalizer(path, args.device, log=lambda _m: None, precision="float32")
        added.append((resident_bytes() - before) / 2**20)
        return model

    broken: list[str] = []
    maps = MapSet(args.checkpoint, "map", load, log=broken.append)
    lines = [f"{args.checkpoint}: {len(maps.maps)} maps on {len(frames)} test frames of "
             f"{args.scene} (float32):", *(f"  {b}" for b in broken)]
    one = float("nan")
    for k in range(1, len(maps.maps) + 1):
        maps.restrict(",".join(maps.names[:k]))
        for f in frames[:2]:
            maps.predict(f.rgb, f.K)
        seconds = []
        for f in frames:
            t0 = time.perf_counter()
            maps.predict(f.rgb, f.K)
            seconds.append(time.perf_counter() - t0)
        ms = statistics.median(seconds) * 1e3
        one = ms if k == 1 else one
        lines.append(f"  {k} map(s) answering: predict {ms:.1f} ms ({ms / one:.2f}x one map); "
                     f"map {maps.names[k - 1]!r} added {added[k - 1]:.0f} MB resident")
    return "\n".join(lines)


def agreement_table(args: LatencyOptions, precisions: list[str]) -> str:
    """Poses of each precision against float32 on the scene's test frames, as text."""
    import numpy as np

    from structpose_ros.core.geometry import pose_errors
    from structpose_ros.evaluation.metrics import pose_agreement
    from structpose_ros.model.quantize import QuantisationError
    from structpose_ros.model.relocalizer import Relocalizer
    from structpose_ros.training.sources import FrameSource, SourceConfig

    source = FrameSource(args.scene, SourceConfig(split="test", max_frames=args.frames))
    frames = [source.get(i) for i in range(len(source))]
    results: dict[str, tuple[list[np.ndarray], float]] = {}
    stages: dict[str, dict[str, float]] = {}
    lines_skipped: list[str] = []
    for p in ["float32", *precisions]:
        try:
            reloc = Relocalizer(args.checkpoint, args.device, log=lambda _m: None, precision=p)
        except QuantisationError as refusal:
            lines_skipped.append(f"  {p}: not measured: {refusal}")
            continue
        for f in frames[:args.warmup]:   # first calls set up kernels: not the predict time
            reloc.predict(f.rgb, f.K)
        t0 = time.perf_counter()
        poses = [reloc.predict(f.rgb, f.K).pose_cam_to_world for f in frames]
        results[p] = (poses, (time.perf_counter() - t0) / len(frames) * 1e3)
        stages[p] = predict_stages(reloc, frames)
    gt = np.stack([np.asarray(f.pose_cam_to_world) for f in frames])
    ref = np.stack(results["float32"][0])
    ref_err = pose_errors(ref, gt)
    lines = [f"{args.checkpoint} on {len(frames)} test frames of {args.scene}:",
             f"  float32: {results['float32'][1]:.1f} ms per predict, median error "
             f"{np.median(ref_err[0]):.4f} m / {np.median(ref_err[1]):.3f} deg"]
    for p in (p for p in precisions if p in results):
        a = pose_agreement(np.stack(results[p][0]), ref, gt)
        lines.append(
            f"  {p}: {results[p][1]:.1f} ms per predict "
            f"({results['float32'][1] / results[p][1]:.2f}x); "
            f"difference from float32 median {a.median_position_m * 1e3:.1f} mm / "
            f"{a.median_rotation_deg:.3f} deg, max {a.max_position_m * 1e3:.1f} mm / "
            f"{a.max_rotation_deg:.3f} deg; median error {a.median_error[0]:.4f} m / "
            f"{a.median_error[1]:.3f} deg ({a.median_position_error_change * 100:+.1f} % / "
            f"{a.median_rotation_error_change * 100:+.1f} %)"
            + (f"; {a.unposed_frames} frame(s) unposed in one of them" if a.unposed_frames
               else ""))
    h, w = frames[0].rgb.shape[:2]
    for p, row in stages.items():
        lines.append(f"  {p} predict, median ms: " + ", ".join(f"{k} {v:.1f}"
                                                             for k, v in row.items()))
    fastest = min(results, key=lambda p: results[p][1])
    ms = results[fastest][1]
    size = "x".join(str(v) for v in Relocalizer(args.checkpoint, "cpu",
                                               log=lambda _m: None).input_size)
    lines.append(f"  [{'PASS' if ms <= PREDICT_TARGET_MS else 'FAIL'}] predict <= "
                 f"{PREDICT_TARGET_MS:g} ms at {size} from {w}x{h} images: fastest {fastest} "
                 f"{ms:.1f} ms ({ms / PREDICT_TARGET_MS:.2f}x the target)")
    return "\n".join(lines + lines_skipped)


def predict_stages(model: Relocalizer, frames: list) -> dict[str, float]:
    """Median milliseconds of each of :data:`PREDICT_STAGES` in ``model.predict``.

    Over ``frames``; the network without the resize, then the rest and the total.
    """
    from structpose_ros.model import relocalizer as module

    spent: dict[str, float] = {}
    originals = {k: getattr(model if owner == "model" else module, name)
                 for k, (owner, name) in PREDICT_STAGES.items()}

    def timed(stage: str, fn: Any) -> Any:
        def run(*args: Any, **kwargs: Any) -> Any:
            t0 = time.perf_counter()
            try:
                return fn(*args, **kwargs)
            finally:
                spent[stage] = spent.get(stage, 0.0) + time.perf_counter() - t0
        return run

    per_frame: list[dict[str, float]] = []
    for k, (owner, name) in PREDICT_STAGES.items():
        setattr(model if owner == "model" else module, name, timed(k, originals[k]))
    try:
        for f in frames:
            spent.clear()
            t0 = time.perf_counter()
            model.predict(f.rgb, f.K)
            total = time.perf_counter() - t0
            row = {k: spent.get(k, 0.0) for k in PREDICT_STAGES}
            row["network"] -= row["resize"]   # prepare runs inside network_outputs
            row["rest"] = total - sum(row.values())
            row["total"] = total
            per_frame.append(row)
    finally:
        for k, (owner, name) in PREDICT_STAGES.items():
            if owner == "model":
                delattr(model, name)
            else:
                setattr(module, name, originals[k])
    return {k: statistics.median(r[k] for r in per_frame) * 1e3 for k in per_frame[0]}
