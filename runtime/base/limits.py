"""The range where each number cookstate takes makes sense, in one place: the command line's argument types,
recogniser files, evaluation plans and the Python API all check against these, before any work.

Beyond them a number is not a setting but a typo or an attack, and fails later in worse ways: a window of 1e22
samples overflowed deque(maxlen=...), a rate of 1e307 Hz overflowed the tick count after 18 s of video, a
timeout of 1e300 s overflowed a thread's wait.
"""

from __future__ import annotations

MAX_RATE_HZ = 1000.0  # samples per second; no camera or bag is sampled faster (sources believe ≤ 1000 fps)
MAX_WINDOW = 1_000_000  # samples in an SMA window: 28 hours at 10 Hz
MAX_SECONDS = 31_536_000.0  # one year: timeouts, ignore_first, annotated times
MAX_THREADS = 256  # onnxruntime threads
AUTO = "auto"  # the thread setting that is not a number: measured at start-up (session.EncoderSession)
DEFAULT_THREADS = AUTO
DEFAULT_TUNE_GENERATIONS = 120  # CMA-ES generations of `cookstate tune` at most (stored/tuning.py)
