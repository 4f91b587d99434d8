"""The one place that builds onnxruntime sessions, with options that suit a small robot PC."""

from __future__ import annotations

import ctypes
import sys
from contextlib import contextmanager
from pathlib import Path

import onnxruntime as ort

from .errors import CookstateError

DEFAULT_THREADS = 2


_M_TRIM_THRESHOLD, _M_MMAP_THRESHOLD = -1, -3  # glibc mallopt parameters


@contextmanager
def _load_buffers_returned_to_the_os():
    """glibc keeps the big temporary buffers of model loading in the heap, so peak RSS lands at random
    between 267 and 320 MB for the int8 ViT-B-32 (measured here). Serving allocations of 128 KiB and more
    with mmap while the session is built returns them on free (228 MB, no slower per frame); afterwards
    the thresholds go to glibc's own upper bounds. Elsewhere than glibc this does nothing."""
    try:
        libc = ctypes.CDLL("libc.so.6") if sys.platform.startswith("linux") else None
        mallopt = libc.mallopt if libc is not None else None
    except (OSError, AttributeError):
        mallopt = None
    if mallopt is not None:
        mallopt(_M_MMAP_THRESHOLD, 128 * 1024)
    try:
        yield
    finally:
        if mallopt is not None:
            mallopt(_M_MMAP_THRESHOLD, 32 * 1024 * 1024)
            mallopt(_M_TRIM_THRESHOLD, 128 * 1024 * 1024)


def make_session(path: str | Path, threads: int = DEFAULT_THREADS) -> ort.InferenceSession:
    if not isinstance(threads, int) or threads < 1:
        raise CookstateError(f"--threads must be a whole number ≥ 1, got {threads!r}")
    options = ort.SessionOptions()
    options.intra_op_num_threads = threads
    options.inter_op_num_threads = 1
    options.execution_mode = ort.ExecutionMode.ORT_SEQUENTIAL
    options.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
    # Spin between the operators of one run (measured here: int8, two crops, 35 -> 27 ms), but stop the
    # moment the run returns, so at 10 Hz the idle pool takes no CPU from planning and control (CPU per
    # frame stayed at ~52 ms; spinning without the stop costs ~76 ms).
    options.add_session_config_entry("session.intra_op.allow_spinning", "1")
    options.add_session_config_entry("session.force_spinning_stop", "1")
    options.log_severity_level = 3
    try:
        with _load_buffers_returned_to_the_os():
            return ort.InferenceSession(str(path), sess_options=options, providers=["CPUExecutionProvider"])
    except Exception as exc:  # onnxruntime raises its own exception types for corrupt files
        raise CookstateError(f"onnxruntime cannot load {path}: {exc}") from None
