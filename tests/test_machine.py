"""eprecon.machine: /proc/cpuinfo parsed, the machine described, the matmul peak
measured."""

from __future__ import annotations

import torch

from eprecon.machine import (
    cpu_info,
    cpu_kernels,
    describe_machine,
    matmul_peak_gflops,
    onednn_fp32_peak_gflops,
    parse_cpuinfo,
)

_EPYC = """processor\t: 0
vendor_id\t: AuthenticAMD
model name\t: AMD EPYC 7B13  64-Core Processor
flags\t\t: fpu sse4_2 avx fma avx2 sha_ni

processor\t: 1
model name\t: AMD EPYC 7B13 64-Core Processor
flags\t\t: fpu
"""

_SAPPHIRE = """model name\t: Intel(R) Xeon(R) Platinum 8481C
flags\t\t: avx avx2 fma avx512f avx512_vnni avx512_bf16 amx_bf16 amx_tile amx_int8
"""


def test_cpuinfo_known_answers():
    assert parse_cpuinfo(_EPYC) == ("AMD EPYC 7B13 64-Core Processor",
                                    ("sse4_2", "avx", "avx2", "fma"))
    model, ext = parse_cpuinfo(_SAPPHIRE)
    assert model == "Intel(R) Xeon(R) Platinum 8481C"
    assert ext == ("avx", "avx2", "fma", "avx512f", "avx512_vnni", "avx512_bf16",
                   "amx_tile", "amx_bf16", "amx_int8")
    assert parse_cpuinfo("") == ("", ())


def test_this_machine_is_described():
    cpu = cpu_info()
    assert cpu.model and cpu.cores >= 1
    text = describe_machine(peaks=False)
    assert cpu.model in text and "threads" in text and "GFLOP/s" not in text


def test_the_kernels_line_names_the_capability_model_and_extensions():
    line = cpu_kernels()
    capability, model, extensions = line.split("; ")
    assert capability == torch.backends.cpu.get_cpu_capability()
    assert model == cpu_info().model
    assert extensions.split() == list(cpu_info().extensions)
    assert cpu_kernels() == line


def test_the_peak_is_a_positive_rate():
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        assert matmul_peak_gflops(torch.float32, n=256, repeats=1) > 0.1
    finally:
        torch.set_num_threads(threads)


def test_the_onednn_peak_is_a_positive_rate_or_absent(monkeypatch):
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        peak = onednn_fp32_peak_gflops(n=256, repeats=1)
        assert (peak is None) == (not torch.backends.mkldnn.is_available())
        assert peak is None or peak > 0.1
        # Without oneDNN there is no figure rather than a wrong one.
        monkeypatch.setattr(torch.backends.mkldnn, "is_available", lambda: False)
        assert onednn_fp32_peak_gflops(n=256, repeats=1) is None
    finally:
        torch.set_num_threads(threads)
