"""The light-guest runs (benchmarks/guest.py) inside the suite, so their figures land in its summary.

Each configuration (runtime int8 at 1, 2 threads and auto; the torch reference) runs paced at 10 Hz from the
loopback MJPEG camera, idle and with one core kept busy, --bench-guest-seconds each. No speed is asserted:
the figures are reported, beside the machine's speed.
"""

from __future__ import annotations

from .guest import CONFIGS, LOADS, guest


def test_light_guest(benchmark, bench_model, bench_settings, bench_results):
    # One round through pytest-benchmark, so its JSON (and the summary) is written with `-k guest` alone too.
    result = benchmark.pedantic(guest, args=(bench_settings["guest_seconds"], bench_model), rounds=1, iterations=1)
    bench_results["guest"] = result
    measured = {(row["config"], row["load"]) for row in result["rows"] if row["samples"] > 0}
    assert measured == {(name, load) for name in CONFIGS for load in LOADS}
