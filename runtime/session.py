"""The one place that builds onnxruntime sessions, with options that suit a small robot PC."""

from __future__ import annotations

from pathlib import Path

import onnxruntime as ort

from .errors import CookstateError

DEFAULT_THREADS = 2


def make_session(path: str | Path, threads: int = DEFAULT_THREADS) -> ort.InferenceSession:
    if not isinstance(threads, int) or threads < 1:
        raise CookstateError(f"--threads must be a whole number ≥ 1, got {threads!r}")
    options = ort.SessionOptions()
    options.intra_op_num_threads = threads
    options.inter_op_num_threads = 1
    options.execution_mode = ort.ExecutionMode.ORT_SEQUENTIAL
    options.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
    # At 10 Hz the pool would otherwise spin between frames and take CPU from planning and control.
    options.add_session_config_entry("session.intra_op.allow_spinning", "0")
    options.log_severity_level = 3
    try:
        return ort.InferenceSession(str(path), sess_options=options, providers=["CPUExecutionProvider"])
    except Exception as exc:  # onnxruntime raises its own exception types for corrupt files
        raise CookstateError(f"onnxruntime cannot load {path}: {exc}") from None
