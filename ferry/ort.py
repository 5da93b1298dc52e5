"""The one ONNX Runtime session setup: CPU only, ``threads`` intra-op threads, one inter-op thread, sequential.

Used by export (parity), quantize (agreement and latency), the profile's latency worker and evaluation, so every
figure we report comes from a session built the same way as the robot's (``ferry_robot.classifier``, which may
not import us). onnxruntime is imported when a session is made, not with this module.
Ground floor: imports nothing of ours.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any


def session_options(threads: int = 2, optimize: bool = True) -> Any:
    """``onnxruntime.SessionOptions`` pinned to ``threads`` intra-op threads, sequential execution, all graph
    optimisations (``optimize=False``: none, for debugging a graph as written), warnings silenced."""
    import onnxruntime as ort

    if threads < 1:
        raise ValueError(f"threads must be >= 1, got {threads}")
    so = ort.SessionOptions()
    so.intra_op_num_threads = threads
    so.inter_op_num_threads = 1
    so.execution_mode = ort.ExecutionMode.ORT_SEQUENTIAL
    so.graph_optimization_level = (ort.GraphOptimizationLevel.ORT_ENABLE_ALL if optimize
                                   else ort.GraphOptimizationLevel.ORT_DISABLE_ALL)
    so.log_severity_level = 3
    return so


def session(path: str | Path, threads: int = 2, optimize: bool = True) -> Any:
    """An ``onnxruntime.InferenceSession`` on the CPU provider with :func:`session_options`."""
    import onnxruntime as ort

    return ort.InferenceSession(str(path), session_options(threads, optimize), providers=["CPUExecutionProvider"])
