"""The host's CPU model and ISA flags, read from /proc/cpuinfo (stdlib only: latency workers import it)."""

from __future__ import annotations

from pathlib import Path

def cpu_model_and_flags() -> tuple[str, list[str]]:
    """("model name" of the first CPU, its flags); ("unknown", []) where /proc/cpuinfo is missing."""
    model, flags = "unknown", []
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name") and model == "unknown":
                model = line.split(":", 1)[1].strip()
            if line.startswith("flags") and not flags:
                flags = line.split(":", 1)[1].split()
    except OSError:
        pass
    return model, flags
