"""The host: CPU model, the ISA flags that matter to our kernels, and the hardware record every stage writes.

Stdlib only at import (the latency workers import it); :func:`hardware` reads torch's thread count when torch is
installed. Ground floor: imports nothing of ours.
"""

from __future__ import annotations

import functools
import os
import platform
from pathlib import Path
from typing import Any, Iterable

# The one list of ISA flags we record, oldest first: SIMD widths (AVX2/AVX-512, FMA, F16C) decide fp32 speed; VNNI
# and AMX decide whether ORT's int8 kernels saturate (export.quantize.TARGETS); BF16 decides torch's bf16 training.
ISA_FLAGS = ("sse4_2", "avx", "avx2", "fma", "f16c", "avx512f", "avx512bw", "avx512_vnni", "avx_vnni",
             "avx512_bf16", "amx_bf16", "amx_int8")


def cpu_model_and_flags() -> tuple[str, list[str]]:
    """("model name" of the first CPU, its flags); ("unknown", []) where /proc/cpuinfo is missing. Read once per
    process (a CPU does not change under a running process); each call returns its own list."""
    model, flags, _ = _cpuinfo()
    return model, list(flags)


def cpu_id(text: str | None = None) -> str | None:
    """The first CPU's vendor, family, model and stepping from /proc/cpuinfo (or its ``text``), e.g.
    "AuthenticAMD family 23 model 49 stepping 0"; None where they are missing. A virtual CPU's "model name" can be
    as bare as "AMD EPYC", which names no generation (Zen 2 and Zen 4 run the same int8 graph 2x apart), so the
    timing records carry this beside it. This host's comes from the one read of /proc/cpuinfo per process."""
    return _cpuinfo()[2] if text is None else _parse_cpu_id(text)


def _parse_cpu_id(text: str) -> str | None:
    keys: dict[str, str | None] = {"vendor_id": None, "cpu family": None, "model": None, "stepping": None}
    for line in text.splitlines():
        if not line.strip():
            break  # the first CPU's block ends at its blank line
        key, _, val = line.partition(":")
        if key.strip() in keys and keys[key.strip()] is None:
            keys[key.strip()] = val.strip()
    if keys["cpu family"] is None or keys["model"] is None:
        return None
    out = f"{keys['vendor_id'] or 'unknown'} family {keys['cpu family']} model {keys['model']}"
    return out + (f" stepping {keys['stepping']}" if keys["stepping"] is not None else "")


@functools.lru_cache(maxsize=1)
def _cpuinfo() -> tuple[str, tuple[str, ...], str | None]:
    """(model name, flags, :func:`cpu_id`) of the first CPU, from one read of /proc/cpuinfo."""
    model, flags = "unknown", []
    try:
        text = Path("/proc/cpuinfo").read_text()
    except OSError:
        return model, (), None
    for line in text.splitlines():
        if line.startswith("model name") and model == "unknown":
            model = line.split(":", 1)[1].strip()
        if line.startswith("flags") and not flags:
            flags = line.split(":", 1)[1].split()
    return model, tuple(flags), _parse_cpu_id(text)


def isa(flags: Iterable[str] | None = None) -> list[str]:
    """The :data:`ISA_FLAGS` present in ``flags`` (default: this host's), in :data:`ISA_FLAGS` order."""
    have = set(cpu_model_and_flags()[1] if flags is None else flags)
    return [f for f in ISA_FLAGS if f in have]


def cpu_busy_s(cpus: Iterable[int] | None = None, stat: str | None = None) -> float | None:
    """Seconds ``cpus`` (default: all) have been busy since boot, per ``/proc/stat`` (or its text ``stat``): user +
    nice + system + irq + softirq; idle, iowait and steal excluded. None where ``/proc/stat`` is missing (not Linux)."""
    want = None if cpus is None else {f"cpu{c}" for c in cpus}
    if stat is None:
        try:
            stat = Path("/proc/stat").read_text()
        except OSError:
            return None
    ticks = 0
    for line in stat.splitlines():
        name, *vals = line.split() or [""]
        if (name == "cpu") if want is None else (name in want):
            user, nice, system, _idle, _iowait, irq, softirq = (int(v) for v in vals[:7])
            ticks += user + nice + system + irq + softirq
    return ticks / os.sysconf("SC_CLK_TCK")


class CpuClock:
    """How much of some CPUs *other* processes used while this one measured: busy seconds of those CPUs minus this
    process's own CPU seconds (all its threads), over the wall time. Unlike the 1-minute load average, which lags
    and counts the measurement's own threads (a latency run on 2 cores raises it towards 2 by itself), this is the
    competition a timing suffered, in CPUs."""

    def __init__(self, cpus: Iterable[int] | None = None):
        self.cpus = None if cpus is None else sorted(cpus)
        self._start = self._now()

    def _now(self) -> tuple[float, float | None, float]:
        """(wall s, busy s of :attr:`cpus`, this process's CPU s)."""
        import time

        t = os.times()
        return time.perf_counter(), cpu_busy_s(self.cpus), t.user + t.system

    def others(self) -> float | None:
        """CPUs' worth of other processes' work on :attr:`cpus` since this clock started (≥ 0); None where the
        busy time is unreadable or no time passed."""
        (w0, b0, o0), (w1, b1, o1) = self._start, self._now()
        if b0 is None or b1 is None or w1 <= w0:
            return None
        return max(0.0, (b1 - b0 - (o1 - o0)) / (w1 - w0))


def bf16_pays(flags: Iterable[str] | None = None) -> bool:
    """Whether torch's bf16 autocast beats fp32 on this CPU for ferry's conv nets: with bf16 units — AMX-BF16 tiles
    (BENCHMARKS.md, "Training throughput": 2.4-2.7x faster) or AVX512-BF16 dot products (2.0x on a Zen 4 EPYC
    without AMX, 2026-12-24); slower where bf16 is emulated (AVX2, AVX-512 without bf16). Depthwise nets lose under
    bf16 even with AMX: their recipes say ``bf16 = false``."""
    return bool({"amx_bf16", "avx512_bf16"} & set(isa(flags)))


def hardware() -> dict[str, Any]:
    """The record's ``hardware``: CPU model, ISA flags, logical cores, torch's intra-op threads (None without
    torch) and the machine type."""
    model_name, flags = cpu_model_and_flags()
    try:
        import torch

        threads: int | None = torch.get_num_threads()
    except ImportError:
        threads = None
    return {"cpu": model_name, "isa": isa(flags), "cores": os.cpu_count(), "torch_threads": threads,
            "machine": platform.machine()}
