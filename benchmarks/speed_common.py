"""Shared timing, peak-memory, FLOP, GEMM-peak and machine helpers of the speed benchmarks.

Each implementation is timed in its own interpreter (:class:`Worker`), once per allocator setting
(the C library's defaults, and the heap retention of ``hspose.allocator``), so that both
implementations are compared under the same setting. The parent steps the workers in turn
(A, B, C, A, B, C, …), so only one computes at a time and each sees the same machine load; between
rounds it measures the GEMM peak, so that every figure has the machine's speed at that time beside it.

Timings are the median of interleaved rounds, synchronised on a GPU; only ratios from one run mean
anything on a shared machine. Peak memory on the CPU is the
resident-set high-water mark of a fresh subprocess above its resident memory before the measured
call; on a GPU it is ``torch.cuda.max_memory_allocated`` above the allocation before it.
"""

from __future__ import annotations

import os
import platform
import statistics
import subprocess
import sys
import time
from collections.abc import Callable

import torch
from torch.utils._python_dispatch import TorchDispatchMode
from torch.utils.flop_counter import FlopCounterMode

__all__ = ["synchronize", "count_flops", "product_seconds", "gemm_peak_gflops", "probe_peak_mb", "rss_probe",
           "cuda_peak_mb", "Worker", "serve", "interleaved_worker_medians", "apply_allocator", "ALLOCATORS",
           "cpu_model", "load_average", "machine_line", "print_baseline_header"]

# Allocator settings every implementation runs under, as columns: glibc's defaults, hspose.allocator.
ALLOCATORS = {"default": "glibc defaults", "retain": "heap retention"}

_REPLY = "@@"  # prefix of the worker protocol's lines (anything else a worker prints is passed through)


def synchronize(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize(device)


def count_flops(fn: Callable[[], object]) -> int:
    """Floating-point operations of the matrix products (mm, addmm, bmm, conv, …) in one call of ``fn``."""
    with FlopCounterMode(display=False) as counter:
        fn()
    return counter.get_total_flops()


class _ProductTimer(TorchDispatchMode):
    """Wall seconds of each matrix-product operator, summed per dtype of its operands."""

    # The index of the first matrix operand. ``linear`` reaches a dispatch mode whole (its mm/addmm
    # run below it), the others as themselves.
    PRODUCTS = {"mm": 0, "bmm": 0, "addmm": 1, "baddbmm": 1, "linear": 0}

    def __init__(self, device: torch.device):
        super().__init__()
        self.device = device
        self.seconds: dict[torch.dtype, float] = {}

    def __torch_dispatch__(self, func, types, args=(), kwargs=None):
        first = self.PRODUCTS.get(func.overloadpacket.__name__)
        if first is None:
            return func(*args, **(kwargs or {}))
        synchronize(self.device)
        start = time.perf_counter()
        out = func(*args, **(kwargs or {}))
        synchronize(self.device)
        dtype = args[first].dtype
        self.seconds[dtype] = self.seconds.get(dtype, 0.0) + time.perf_counter() - start
        return out


def product_seconds(fn: Callable[[], object], device: torch.device) -> dict[torch.dtype, float]:
    """Seconds that one call of ``fn`` spends inside linear / mm / addmm / bmm / baddbmm, per operand dtype.

    Each operator is timed where it runs (a Python hook around it, so the call as a whole runs
    slower than untimed; only the products' own times are meant).
    """
    timer = _ProductTimer(device)
    with timer:
        fn()
    return timer.seconds


def gemm_peak_gflops(device: torch.device, size: int = 4096, repeats: int = 3,
                     dtype: torch.dtype = torch.float32) -> float:
    """GFLOP/s of a large ``torch.mm`` of ``dtype`` (float32: the machine's GEMM peak) at the current
    thread count."""
    a = torch.randn(size, size, device=device).to(dtype)
    b = torch.randn(size, size, device=device).to(dtype)
    torch.mm(a, b)
    synchronize(device)
    best = float("inf")
    for _ in range(repeats):
        start = time.perf_counter()
        torch.mm(a, b)
        synchronize(device)
        best = min(best, time.perf_counter() - start)
    return 2 * size ** 3 / best / 1e9


def _status_kb(key: str) -> int:
    with open("/proc/self/status") as f:
        for line in f:
            if line.startswith(key):
                return int(line.split()[1])
    raise RuntimeError(f"{key} not in /proc/self/status")


def rss_probe(fn: Callable[[], object]) -> float:
    """Peak resident MB of one ``fn()`` above the resident memory before it (call in a fresh process)."""
    # Linux keeps the parent's RSS high-water mark across fork/exec: reset it (clear_refs 5),
    # so the peak below is this process's own.
    with open("/proc/self/clear_refs", "w") as f:
        f.write("5")
    before = _status_kb("VmRSS:")
    fn()
    return (_status_kb("VmHWM:") - before) / 1024


def cuda_peak_mb(fn: Callable[[], object], device: torch.device) -> float:
    synchronize(device)
    torch.cuda.reset_peak_memory_stats(device)
    before = torch.cuda.memory_allocated(device)
    fn()
    synchronize(device)
    return (torch.cuda.max_memory_allocated(device) - before) / 2 ** 20


def probe_peak_mb(script: str, args: list[str]) -> float:
    """Run ``script --probe-memory …`` in a fresh interpreter; it prints the peak MB on its last line."""
    out = subprocess.run([sys.executable, script, "--probe-memory", *args], capture_output=True, text=True)
    if out.returncode != 0:
        raise RuntimeError(f"memory probe failed: {out.stderr[-2000:]}")
    return float(out.stdout.strip().splitlines()[-1])


def apply_allocator(name: str) -> None:
    """In a worker: ``retain`` applies hspose.allocator's heap retention, ``default`` leaves glibc's."""
    if name == "retain":
        from hspose.allocator import retain_freed_memory

        if not retain_freed_memory():
            raise SystemExit("hspose.allocator.retain_freed_memory() did not take effect here")


def serve(fn: Callable[[], object], device: torch.device) -> None:
    """Worker side: warm up once, then time one ``fn()`` per ``run`` line read from stdin."""
    fn()
    synchronize(device)
    print(_REPLY, "ready", flush=True)
    for line in sys.stdin:
        if line.strip() != "run":
            break
        synchronize(device)
        start = time.perf_counter()
        fn()
        synchronize(device)
        print(_REPLY, time.perf_counter() - start, flush=True)


class Worker:
    """One implementation in a fresh interpreter (``script --worker …``), timed on request."""

    def __init__(self, script: str, args: list[str]):
        self.process = subprocess.Popen([sys.executable, script, "--worker", *args], stdin=subprocess.PIPE,
                                        stdout=subprocess.PIPE, text=True)
        self._reply()

    def _reply(self) -> str:
        for line in self.process.stdout:
            if line.startswith(_REPLY):
                return line[len(_REPLY):].strip()
            print(line, end="")
        raise RuntimeError(f"benchmark worker exited with {self.process.wait()}")

    def time_call(self) -> float:
        self.process.stdin.write("run\n")
        self.process.stdin.flush()
        return float(self._reply())

    def close(self) -> None:
        if self.process.poll() is None:
            self.process.stdin.close()
            self.process.wait()


def interleaved_worker_medians(workers: dict[str, Worker], rounds: int,
                               between_rounds: Callable[[], float] | None = None) -> dict[str, float]:
    """Median seconds per worker over ``rounds`` interleaved rounds (each worker warmed up at start).

    ``between_rounds`` (e.g. a GEMM-peak measurement) runs after each round, while every worker
    waits; the median of what it returns comes back under the key ``"between_rounds"``.
    """
    times: dict[str, list[float]] = {name: [] for name in workers}
    extra: list[float] = []
    try:
        for _ in range(rounds):
            for name, worker in workers.items():
                times[name].append(worker.time_call())
            if between_rounds is not None:
                extra.append(between_rounds())
    finally:
        for worker in workers.values():
            worker.close()
    medians = {name: statistics.median(values) for name, values in times.items()}
    if extra:
        medians["between_rounds"] = statistics.median(extra)
    return medians


def cpu_model() -> str:
    """The CPU's model name (``/proc/cpuinfo``; elsewhere what ``platform`` knows)."""
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if line.startswith("model name"):
                    return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine()


def load_average() -> str:
    """The 1-, 5- and 15-minute load averages, or "n/a" where the system has none."""
    try:
        return " ".join(f"{value:.2f}" for value in os.getloadavg())
    except OSError:
        return "n/a"


def machine_line(threads: int, device: torch.device) -> str:
    """One line naming the machine: CPU model, logical CPUs, torch threads, load average (and the GPU)."""
    line = (f"machine: {cpu_model()}, {os.cpu_count()} logical CPUs, {threads} torch threads, "
            f"load average {load_average()}")
    if device.type == "cuda":
        line += f", GPU {torch.cuda.get_device_name(device)}"
    return line


def print_baseline_header(official_repo, official_call: str, fallback_note: str, allocators) -> str:
    """The lines every side-by-side table starts with: which baseline runs, how GEMM is measured, and
    and returns the allocator settings' column-group header (both implementations run under each)."""
    if official_repo is not None:
        from official_code import OFFICIAL_COMMIT, OFFICIAL_REPOSITORY, official_fingerprint

        print(f"baseline: the official code ({OFFICIAL_REPOSITORY} at {OFFICIAL_COMMIT}, sources "
              f"{official_fingerprint(official_repo)}): {official_call}")
    else:
        print(f"baseline: re-implementation (benchmarks/official_style.py; no --official-repo given){fallback_note}")
    print("GEMM: 4096² float32 torch.mm GFLOP/s, median of the measurements between rounds")
    return "".join(f" | {ALLOCATORS[a]:^42}" for a in allocators)
