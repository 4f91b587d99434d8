"""A weighted ensemble's costs (benchmarks/ensemble.py) inside the suite, so their figures land in its summary.

No speed is asserted (timings are noisy here): the figures are reported beside their goals. What is asserted is
that every figure was measured, and what the tuner must do whatever the machine: put the planted pairs first and
write the same file each time.
"""

from __future__ import annotations

from .ensemble import ensemble_costs


def test_weighted_ensemble(benchmark, bench_model, bench_video, bench_settings, bench_results):
    frames = min(40, bench_settings["video_frames"])
    result = benchmark.pedantic(ensemble_costs, args=(bench_model, bench_video, 20, 4, frames), rounds=1, iterations=1)
    bench_results["ensemble"] = result
    tune, sample = result["tune"], result["per_sample"]
    assert tune["sentences"] == 40 and tune["references"] == 4 and tune["samples_per_reference"] == 3000
    assert tune["cold_s"] > 0 and tune["cached_s"] > 0  # ensemble.py checks cold embedded all, cached found all
    assert tune["planted_first"] and tune["same_file_each_time"]
    assert sample["pair_ms"] > 0 and sample["ensemble_ms"] > 0 and sample["frames"] == frames
