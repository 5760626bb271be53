"""What this machine's CPU computes natively (standard library only: read from ``/proc/cpuinfo``)."""

from __future__ import annotations

from pathlib import Path


def native_bf16() -> bool | None:
    """Whether this CPU computes bf16 matmuls natively: x86 with AVX512-BF16 or AMX-BF16, Arm with the BF16
    extension (its ``/proc/cpuinfo`` flags); None where that cannot be read (then nothing is changed).

    A flag, not a timing: every process of a run must decide alike (a rank in fp32 beside one in bf16 is a
    collective of the wrong size). Without it (AVX2 only, e.g. many AMD EPYC and laptop parts) a bf16 matmul
    was measured 48x slower than fp32 on this machine, a bf16-mixed stage-1 step 10-40x slower."""
    try:
        text = Path("/proc/cpuinfo").read_text()
    except OSError:
        return None
    flags = set()
    for line in text.splitlines():
        if line.lower().startswith(("flags", "features")):
            flags.update(line.split(":", 1)[1].split())
    if not flags:
        return None
    return bool(flags & {"avx512_bf16", "amx_bf16", "bf16"})


__all__ = ["native_bf16"]
