"""The prompt lab's costs (benchmarks/lab.py) inside the suite, so their figures land in its summary.

No speed is asserted (timings are noisy here): the figures are reported beside their goals. What is asserted
is that every figure was measured.
"""

from __future__ import annotations

from .lab import lab


def test_prompt_lab(benchmark, bench_model, bench_video, bench_settings, bench_results):
    pairs = bench_settings["lab_pairs"]
    result = benchmark.pedantic(lab, args=(bench_model, bench_video, pairs, 5 * pairs), rounds=1, iterations=1)
    bench_results["lab"] = result
    assert result["rescore"]["samples"] == 3000 and result["rescore"]["pairs"] == 16
    assert result["new_sentences"]["ranked_rows"] == 2 * bench_settings["lab_pairs"]
    assert result["run"]["samples_per_s_embeddings_on"] > 0 and result["run"]["samples_per_s_embeddings_off"] > 0
    new = result["sentences"]  # lab.py checks that cold embedded every sentence and warm found every one cached
    assert new["references"] == 4 and new["pairs"] == pairs and new["big_pairs"] == 5 * pairs
    assert new["warm_s"] > 0 and new["big_rss_mb"] > 0 and new["screened_cold_s"] > 0
    assert {p: set(by_threads) for p, by_threads in new["tower"].items()} == {"fp32": {"1", "2"}, "int8": {"1", "2"}}
