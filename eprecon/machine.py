"""The machine a figure was measured on: the CPU's model and vector extensions, the math
library torch calls, and torch's measured matmul peak.

The project's CPUs differ by 4-6x in matmul throughput (Intel with AVX-512 and AMX, AMD
EPYC with AVX2 only), so every timing is reported beside these.
"""

from __future__ import annotations

import functools
import os
import platform
import re
import time
from dataclasses import dataclass

# The extensions that decide which kernels torch's math libraries pick, in the order a
# reader compares machines by.
VECTOR_EXTENSIONS = ("sse4_2", "avx", "avx2", "fma", "avx512f", "avx512_vnni",
                     "avx512_bf16", "amx_tile", "amx_bf16", "amx_int8", "neon", "asimd")


@dataclass(frozen=True)
class CpuInfo:
    """model: the CPU's name; extensions: which of `VECTOR_EXTENSIONS` it has;
    cores: the cores this process may run on."""

    model: str
    extensions: tuple[str, ...]
    cores: int


def parse_cpuinfo(text: str) -> tuple[str, tuple[str, ...]]:
    """(model name, vector extensions) from the text of Linux's /proc/cpuinfo (the first
    processor's entry; "" and () where it does not say)."""
    model = ""
    flags: set[str] = set()
    for line in text.splitlines():
        key, _, value = line.partition(":")
        key = key.strip().lower()
        if key in ("model name", "hardware", "cpu model") and not model:
            model = value.strip()
        elif key in ("flags", "features") and not flags:
            flags = set(value.split())
    model = re.sub(r"\s+", " ", model)
    return model, tuple(e for e in VECTOR_EXTENSIONS if e in flags)


def cpu_info() -> CpuInfo:
    """This machine's `CpuInfo` (on other systems than Linux: the platform's processor
    name and no extensions)."""
    model, extensions = "", ()
    try:
        with open("/proc/cpuinfo") as f:
            model, extensions = parse_cpuinfo(f.read())
    except OSError:
        pass
    try:
        cores = len(os.sched_getaffinity(0))
    except AttributeError:
        cores = os.cpu_count() or 1
    return CpuInfo(model or platform.processor() or platform.machine(), extensions, cores)


@functools.lru_cache(maxsize=1)
def native_bf16() -> bool:
    """Whether this CPU multiplies bfloat16 matrices in hardware (AVX512-BF16 or AMX-BF16).

    Where it does, bf16 matrix products are several times faster than fp32 (2026-12-25,
    AMD EPYC with AVX512-BF16, 2 threads: the scene refiner's products 9.4 against 40 ms,
    4.2x); where it does not, ~100x slower (`matmul_peak_gflops`).
    """
    extensions = cpu_info().extensions
    return "avx512_bf16" in extensions or "amx_bf16" in extensions


def cpu_kernels() -> str:
    """What picks torch's CPU kernels here, as one comparable line: its CPU capability
    ("AVX2", "AVX512", ...), the CPU's model and its vector extensions. Dense convolutions
    (oneDNN) split their sums by these, so runs agree bit for bit only where this line
    does (and the thread count)."""
    import torch

    info = cpu_info()
    return (f"{torch.backends.cpu.get_cpu_capability()}; {info.model}; "
            f"{' '.join(info.extensions)}")


def torch_blas() -> str:
    """The BLAS torch was built with, as its build configuration names it (e.g. "mkl",
    "open"), and whether oneDNN (mkldnn) is available."""
    import torch

    config = torch.__config__.show()
    found = re.search(r"BLAS_INFO=(\w+)", config)
    blas = found.group(1) if found else "unknown"
    return f"BLAS {blas}, oneDNN {'on' if torch.backends.mkldnn.is_available() else 'off'}"


def _square_product_rate(product, dtype: object, n: int, repeats: int,
                         max_seconds: float) -> float:
    """Best GFLOP/s of `product(a, b)` on square (size, size) operands in `dtype`, the
    size growing from 256 up to `n` while one product takes under `max_seconds`."""
    import torch

    size = 256
    while True:
        a = torch.randn(size, size).to(dtype)
        b = torch.randn(size, size).to(dtype)
        t = time.perf_counter()
        product(a, b)
        once = time.perf_counter() - t
        if size >= n or once * 8 > max_seconds:
            break
        size *= 2
    best = float("inf")
    for _ in range(repeats):
        t = time.perf_counter()
        product(a, b)
        best = min(best, time.perf_counter() - t)
    return 2 * size ** 3 / best / 1e9


def matmul_peak_gflops(dtype: object, n: int = 2048, repeats: int = 4,
                       max_seconds: float = 0.25) -> float:
    """Best GFLOP/s of a square `torch.mm` in `dtype` at torch's current thread count.

    The size grows from 256 up to `n` while one product takes under `max_seconds`: a CPU
    without native bf16 runs bf16 matmuls ~100x slower than fp32 (a 2048^3 one took over
    a minute on AMD EPYC), and the peak is a rate, which a smaller product measures too.
    """
    import torch

    return _square_product_rate(torch.mm, dtype, n, repeats, max_seconds)


def onednn_linear_op():
    """torch's oneDNN linear op, `op(x (N, K), weight (O, K), bias (O,) or None, "none" |
    "relu", [], "") -> (N, O)` (`torch.ops.mkldnn._linear_pointwise`, what torch's
    compiler emits for linear layers on CPU), or None where this torch lacks it or
    oneDNN."""
    import torch

    op = getattr(getattr(torch.ops, "mkldnn", None), "_linear_pointwise", None)
    return op if op is not None and torch.backends.mkldnn.is_available() else None


def onednn_fp32_peak_gflops(n: int = 2048, repeats: int = 4,
                            max_seconds: float = 0.25) -> float | None:
    """Best GFLOP/s of a square fp32 product through oneDNN (`onednn_linear_op`) at
    torch's current thread count, sized as `matmul_peak_gflops`; None where torch has no
    oneDNN.

    Why beside the BLAS figure: torch's fp32 `mm` calls its BLAS, and MKL takes a generic
    code path on AMD CPUs, while oneDNN (which runs torch's convolutions) picks its
    kernels by the vector extensions alone. On an AMD EPYC with AVX-512 (2026-12-25,
    2 threads) MKL reached 140-147 GFLOP/s at 2048^3 and oneDNN 282-300.
    """
    import torch

    op = onednn_linear_op()
    if op is None:
        return None
    try:
        return _square_product_rate(lambda a, w: op(a, w, None, "none", [], ""),
                                    torch.float32, n, repeats, max_seconds)
    except RuntimeError:  # a torch built without this op's kernels
        return None


def describe_machine(peaks: bool = True) -> str:
    """One line: CPU model, cores, extensions, torch's BLAS, threads and (with `peaks`)
    the measured fp32 (BLAS, and oneDNN where torch has it) and bf16 matmul peaks, for
    beside a figure."""
    import torch

    cpu = cpu_info()
    extensions = " ".join(cpu.extensions) or "no extensions listed"
    text = (f"{cpu.model}, {cpu.cores} cores ({extensions}); torch {torch.__version__}, "
            f"{torch_blas()}, {torch.get_num_threads()} threads")
    if peaks:
        onednn = onednn_fp32_peak_gflops()
        text += (f"; matmul peak fp32 {matmul_peak_gflops(torch.float32):.0f}"
                 + ("" if onednn is None else f" (oneDNN {onednn:.0f})")
                 + f", bf16 {matmul_peak_gflops(torch.bfloat16):.0f} GFLOP/s")
    return text
