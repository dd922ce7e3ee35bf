"""dds bench's CPU description (studies/bench.cpu_info): model and vector extensions from /proc/cpuinfo's text."""

from __future__ import annotations

import platform
from pathlib import Path

import torch

from dds_model.studies.bench import cpu_info, cpu_line

# Abridged /proc/cpuinfo of two cores: the fields cpu_info reads come from the first one.
INTEL_AVX512 = """processor\t: 0
vendor_id\t: GenuineIntel
model name\t: Intel(R) Xeon(R) Platinum 8375C CPU @ 2.90GHz
flags\t\t: fpu sse sse2 ssse3 fma sse4_1 sse4_2 avx f16c avx2 avx512f avx512dq avx512cd avx512bw avx512vl avx512_vnni

processor\t: 1
model name\t: something else
flags\t\t: fpu sse
"""
AMD_AVX2 = """processor\t: 0
vendor_id\t: AuthenticAMD
model name\t: AMD EPYC
flags\t\t: fpu sse sse2 pni ssse3 fma sse4_1 sse4_2 avx f16c avx2 bmi2 sha_ni vaes vpclmulqdq
"""
ARM = """processor\t: 0
BogoMIPS\t: 243.75
Features\t: fp asimd evtstrm aes pmull sha1 sha2 crc32 atomics fphp asimdhp cpuid asimdrdm sve
CPU implementer\t: 0x41
"""


def test_cpu_info_reads_the_model_and_the_vector_extensions():
    intel = cpu_info(INTEL_AVX512)
    assert intel["model"] == "Intel(R) Xeon(R) Platinum 8375C CPU @ 2.90GHz"
    assert intel["vector_extensions"] == ["sse4_2", "avx", "avx2", "fma", "avx512f", "avx512bw", "avx512vl",
                                          "avx512_vnni"]  # fmt: skip
    amd = cpu_info(AMD_AVX2)
    assert amd["model"] == "AMD EPYC" and amd["vector_extensions"] == ["sse4_2", "avx", "avx2", "fma"]
    arm = cpu_info(ARM)  # no model name: the platform's processor or architecture
    assert arm["model"] == (platform.processor() or platform.machine())
    assert arm["vector_extensions"] == ["asimd", "sve"]
    assert cpu_info("")["vector_extensions"] == []
    for info in (intel, amd, arm):
        assert info["torch_capability"] == torch.backends.cpu.get_cpu_capability()
    assert cpu_line(amd) == f"CPU AMD EPYC (sse4_2 avx avx2 fma; torch dispatches {amd['torch_capability']})"


def test_cpu_info_of_this_machine():
    text = Path("/proc/cpuinfo").read_text()
    info = cpu_info()
    models = [line.split(":", 1)[1].strip() for line in text.splitlines() if line.startswith("model name")]
    flags = next(line for line in text.splitlines() if line.startswith(("flags", "Features"))).split(":", 1)[1].split()
    assert info["model"] == (models[0] if models else platform.processor() or platform.machine())
    assert info["vector_extensions"] and set(info["vector_extensions"]) <= set(flags)
    assert info["torch_capability"] in ("DEFAULT", "AVX2", "AVX512", "ZVECTOR", "SVE256", "NEON")
    if info["torch_capability"] == "AVX512":  # torch dispatches to what the CPU has
        assert "avx512f" in info["vector_extensions"]
