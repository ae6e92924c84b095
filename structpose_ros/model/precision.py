"""The arithmetic the network runs in: float32, bfloat16 or float16 autocast, or int8.

The solvers always run in float64 (:mod:`structpose_ros.model.solver`); only the network's
convolutions change (int8: :mod:`structpose_ros.model.quantize`). ``auto`` follows one rule:
bfloat16 on a CUDA device that supports it, float16 on other CUDA devices; on a CPU whose
flags (Linux ``/proc/cpuinfo``) include ``amx_bf16``, bfloat16; on other CPUs int8 where the
CPU has AVX2 and the checkpoint's int8 calibration passed its agreement check with float32
(``structpose quantize``: :data:`INT8_TOLERANCE` on validation frames), else bfloat16 where
the CPU has ``avx512_bf16``, else float32 (a CPU without bf16 units emulates bfloat16,
slower than float32). Training never takes int8. ``structpose bench latency`` measures each.
"""

from __future__ import annotations

import contextlib
from pathlib import Path
from typing import Any

import torch

from structpose_ros.model.config import PRECISIONS

#: The bf16 units that make bfloat16 faster than a checked int8 (AMX tiles; with
#: avx512_bf16 alone int8 was 2.5x faster than bfloat16 at 160x120, README "Precision").
AMX_BF16_FLAG = "amx_bf16"
#: CPU flags that mean bf16 arithmetic in hardware.
BF16_FLAGS = (AMX_BF16_FLAG, "avx512_bf16")
#: CPU flags worth printing beside a latency table.
ISA_FLAGS = ("avx2", "avx512f", "avx512_vnni", "avx_vnni", "avx512_bf16", "amx_bf16",
             "amx_int8", "amx_tile")


#: CPU flag fbgemm's int8 kernels need.
INT8_FLAG = "avx2"
#: How far int8 may move poses from float32 on validation frames for ``auto`` to take it:
#: the largest position (m) and rotation (deg) difference of any frame, and the relative
#: change of the median position and rotation error (the bfloat16 bar of issue 13).
INT8_TOLERANCE = {"max_position_m": 0.02, "max_rotation_deg": 0.5, "median_change": 0.05}


class PrecisionError(ValueError):
    """A precision the device cannot run; the message names it."""


def _cpuinfo_field(key: str, cpuinfo: str | Path) -> str | None:
    """The first ``key : value`` of /proc/cpuinfo, or None (no such file or field)."""
    try:
        text = Path(cpuinfo).read_text()
    except OSError:
        return None
    for line in text.splitlines():
        if line.startswith(key):
            return line.split(":", 1)[1].strip()
    return None


def cpu_flags(cpuinfo: str | Path = "/proc/cpuinfo") -> set[str]:
    """The CPU's feature flags (empty where /proc/cpuinfo is not there)."""
    return set((_cpuinfo_field("flags", cpuinfo) or "").split())


def cpu_model_name(cpuinfo: str | Path = "/proc/cpuinfo") -> str:
    """The CPU's model name ("unknown CPU" where /proc/cpuinfo does not say)."""
    return _cpuinfo_field("model name", cpuinfo) or "unknown CPU"


def resolve_precision(name: str, device: torch.device, flags: set[str] | None = None,
                      int8_checked: bool | None = None) -> tuple[str, str]:
    """(precision to run, why) for ``name`` on ``device``; PrecisionError when impossible.

    ``int8_checked``: whether the checkpoint's int8 calibration passed its agreement check;
    None where int8 is no candidate (training). Only ``auto`` reads it.
    """
    if name not in PRECISIONS:
        raise PrecisionError(f"precision must be one of {list(PRECISIONS)}, got {name!r}")
    cuda = device.type == "cuda"
    if name == "float16" and not cuda:
        raise PrecisionError("precision float16 runs on CUDA only (use bfloat16 or float32 on "
                             "a CPU)")
    flags = cpu_flags() if flags is None else flags
    if name == "int8":
        if cuda:
            raise PrecisionError("precision int8 runs on the CPU only (use bfloat16 or float16 "
                                 "on CUDA)")
        if INT8_FLAG not in flags:
            raise PrecisionError(f"precision int8 needs a CPU with {INT8_FLAG} (fbgemm's int8 "
                                 "kernels); this one has none")
    if name != "auto":
        return name, "requested"
    if cuda:
        if torch.cuda.is_bf16_supported():
            return "bfloat16", "auto: the GPU supports bfloat16"
        return "float16", "auto: a GPU without bfloat16"
    found = [f for f in BF16_FLAGS if f in flags]
    if AMX_BF16_FLAG in flags:
        return "bfloat16", f"auto: the CPU has {', '.join(found)}"
    if int8_checked and INT8_FLAG in flags:
        return "int8", (f"auto: the CPU has {INT8_FLAG} and no {AMX_BF16_FLAG}, and the "
                        "checkpoint's int8 calibration passed its agreement check")
    if found:
        return "bfloat16", f"auto: the CPU has {', '.join(found)}"
    return "float32", (f"auto: the CPU has none of {', '.join(BF16_FLAGS)}"
                       + ("; the checkpoint has no int8 calibration that passed its check"
                          if int8_checked is False and INT8_FLAG in flags else ""))


def autocast(precision: str, device: torch.device) -> Any:
    """The context the network runs in for ``precision`` (a no-op for float32 and int8)."""
    if precision in ("float32", "int8"):
        return contextlib.nullcontext()
    dtype = torch.bfloat16 if precision == "bfloat16" else torch.float16
    return torch.autocast(device_type=device.type, dtype=dtype)


__all__ = ["AMX_BF16_FLAG", "BF16_FLAGS", "INT8_FLAG", "INT8_TOLERANCE", "ISA_FLAGS", "PRECISIONS",
           "PrecisionError", "autocast", "cpu_flags", "cpu_model_name", "resolve_precision"]
