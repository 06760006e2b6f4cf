"""Timing, memory and the machine the benchmarks ran on.

Timing (``synchronize``, ``Timer``), memory (``reset_peak_memory``, ``peak_memory_mb``: CUDA
``max_memory_allocated``, CPU peak RSS ``VmHWM`` of this process; ``current_rss_mb``, ``peak_rss_mb``), the
statistics the reports use (``median``, ``ratio``) and the machine description (``machine_info``,
``load_status``). Units: seconds, MiB (``MB`` = 2^20 bytes).
"""

from __future__ import annotations

import os
import platform
import resource
import time
from typing import Any, Dict, Optional, Sequence

import torch

from endoufm.devices import cpu_model

__all__ = ["MB", "synchronize", "Timer", "reset_peak_memory", "peak_memory_mb", "current_rss_mb", "peak_rss_mb",
           "median", "ratio", "load_status", "machine_info"]

MB = 2 ** 20


def synchronize(device: torch.device | str) -> None:
    """Wait for queued CUDA work (a no-op on the CPU) so that wall-clock times are the work's."""
    if torch.device(device).type == "cuda":
        torch.cuda.synchronize(device)


class Timer:
    """``with Timer(device) as t: ...``; ``t.seconds`` after the block (CUDA synchronised at both ends)."""

    def __init__(self, device: torch.device | str = "cpu") -> None:
        self.device = device
        self.seconds = float("nan")

    def __enter__(self) -> "Timer":
        synchronize(self.device)
        self._start = time.perf_counter()
        return self

    def __exit__(self, *exc) -> None:
        synchronize(self.device)
        self.seconds = time.perf_counter() - self._start


def _proc_status_kb(field: str) -> Optional[int]:
    try:
        with open("/proc/self/status") as f:
            for line in f:
                if line.startswith(field + ":"):
                    return int(line.split()[1])
    except OSError:
        return None
    return None


def current_rss_mb() -> float:
    """Resident set size of this process now (MiB); NaN where /proc is missing."""
    kb = _proc_status_kb("VmRSS")
    return kb / 1024.0 if kb is not None else float("nan")


def peak_rss_mb() -> float:
    """Peak resident set size of this process so far (MiB): ``VmHWM``, else ``getrusage`` ``ru_maxrss``."""
    kb = _proc_status_kb("VmHWM")
    if kb is None:
        rss = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
        kb = rss // 1024 if platform.system() == "Darwin" else rss  # bytes on macOS, KiB on Linux
    return kb / 1024.0


def reset_peak_memory(device: torch.device | str) -> None:
    """CUDA: reset ``max_memory_allocated``. CPU: nothing can reset ``VmHWM``; measure in a fresh process."""
    if torch.device(device).type == "cuda":
        torch.cuda.reset_peak_memory_stats(device)


def peak_memory_mb(device: torch.device | str) -> float:
    """CUDA: ``torch.cuda.max_memory_allocated`` (MiB) since the last reset; CPU: peak RSS of this process."""
    if torch.device(device).type == "cuda":
        return torch.cuda.max_memory_allocated(device) / MB
    return peak_rss_mb()


def median(values: Sequence[float]) -> float:
    """Median (NaN for an empty list)."""
    vals = sorted(values)
    if not vals:
        return float("nan")
    mid = len(vals) // 2
    return vals[mid] if len(vals) % 2 else 0.5 * (vals[mid - 1] + vals[mid])


def ratio(a: float, b: float) -> float:
    """``a / b`` (NaN when b is 0)."""
    return a / b if b else float("nan")


def load_status() -> Dict[str, Any]:
    """1/5/15-minute load averages and the CPU count (the CPU may be shared)."""
    try:
        load = list(os.getloadavg())
    except OSError:
        load = []
    return {"loadavg": load, "cpu_count": os.cpu_count()}


def machine_info(device: torch.device | str = "cpu") -> Dict[str, Any]:
    """CPU model, core count, torch threads, torch/Python versions, GPU name (CUDA), load averages."""
    info = {
        "cpu_model": cpu_model(),
        "cpu_count": os.cpu_count(),
        "torch_threads": torch.get_num_threads(),
        "torch_version": torch.__version__,
        "python_version": platform.python_version(),
        "platform": platform.platform(),
    }
    if torch.device(device).type == "cuda":
        info["gpu"] = torch.cuda.get_device_name(device)
    info["cuda_version"] = torch.version.cuda  # the CUDA torch was built with (None: a CPU-only build)
    info["cuda_available"] = torch.cuda.is_available()
    info.update(load_status())
    return info
