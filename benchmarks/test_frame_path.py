"""The whole frame path, per frame: decode (real MJPG file) -> 2 crops -> preprocess -> one batched
encode -> 4 state changes scored -> 8 SMA recognisers updated. Runtime (fp32/int8 x 1/2 threads) first,
then the open_clip + torch reference, so torch is not loaded in this process while the runtime is timed.

Random weights (pretrained=None): the speed is real, recognition is not measured.
The one timed assertion is the CI gate: int8, two regions, 2 threads must reach 10 frames/s.
"""

from __future__ import annotations

import statistics

import numpy as np
import pytest

from .assets import torch_free_check
from .environment import contention, cpu_sample
from .framepath import PROMPTS, ReferencePath, RuntimePath, folder_text_embeddings, region_boxes

RUNTIME_CONFIGS = [("int8", 2), ("int8", 1), ("fp32", 2), ("fp32", 1)]
GATE_CONFIG = "runtime-int8-2t"
GROUP = "frame path: 2 regions, 4 changes, 8 recognisers (ms per frame)"


def config_name(engine: str, precision: str, threads: int) -> str:
    return f"{engine}-{precision}-{threads}t"


def _describe(
    benchmark, path, name: str, engine: str, precision: str, threads: int, settings: dict, load: dict
) -> None:
    data = np.asarray(benchmark.stats.stats.data) * 1e3
    benchmark.extra_info.update(
        kind="frame_path",
        config=name,
        engine=engine,
        precision=precision,
        threads=threads,
        regions=len(region_boxes()),
        prompts=len(PROMPTS),
        recognizers=len(region_boxes()) * len(PROMPTS),
        frames=int(data.size),
        warmup=settings["warmup"],
        median_ms=float(np.median(data)),
        p90_ms=float(np.percentile(data, 90)),
        torch_in_process=bool(torch_free_check()),
        events=path.events,
        # the encoder that ran (int8 falls back to fp32 where it is not accurate on this CPU), and why
        encoder=path.model.encoder_record() if engine == "runtime" else None,
        **load,
    )


def _breakdown(bench_results: dict, name: str, path, frames: int) -> None:
    if frames <= 0:
        return
    stages = path.breakdown(frames)
    medians = {stage: statistics.median(values) for stage, values in stages.items()}
    medians["sum"] = sum(medians.values())
    bench_results.setdefault("breakdown_ms", {})[name] = {k: round(v, 3) for k, v in medians.items()}


@pytest.mark.benchmark(group=GROUP)
@pytest.mark.parametrize("precision,threads", RUNTIME_CONFIGS, ids=[f"{p}-{t}t" for p, t in RUNTIME_CONFIGS])
def test_runtime(benchmark, bench_model, bench_video, bench_settings, bench_results, precision, threads):
    name = config_name("runtime", precision, threads)
    path = RuntimePath(bench_model, bench_video, precision, threads)
    try:
        before = cpu_sample()
        benchmark.pedantic(
            path.step, rounds=bench_settings["frames"], warmup_rounds=bench_settings["warmup"], iterations=1
        )
        load = contention(before, cpu_sample())
        assert path.frames == bench_settings["frames"] + bench_settings["warmup"]
        assert np.all(np.isfinite(path.p_pos)) and path.p_pos.shape == (2, len(PROMPTS))
        _describe(benchmark, path, name, "runtime", precision, threads, bench_settings, load)
        _breakdown(bench_results, name, path, bench_settings["breakdown_frames"])
    finally:
        path.close()
    if name == GATE_CONFIG:
        fps, gate = 1.0 / benchmark.stats.stats.median, bench_settings["gate_fps"]
        assert fps >= gate, f"CI gate: int8, two regions, 2 threads runs at {fps:.1f} frames/s, under {gate:g} frames/s"


@pytest.mark.benchmark(group=GROUP)
def test_torch_reference(benchmark, bench_model, bench_video, bench_settings, bench_results):
    """open_clip.create_model_and_transforms('ViT-B-32', pretrained=None), its preprocess on PIL crops,
    encode_image on the batch of 2 under no_grad, torch.set_num_threads(2), cosine with text embeddings
    computed once before the loop, softmax, a python SMA."""
    name = config_name("torch", "fp32", 2)
    path = ReferencePath(bench_video, threads=2)
    try:
        _parity(path, bench_model, bench_video, bench_results)
        before = cpu_sample()
        benchmark.pedantic(
            path.step, rounds=bench_settings["frames"], warmup_rounds=bench_settings["warmup"], iterations=1
        )
        load = contention(before, cpu_sample())
        assert path.frames == bench_settings["frames"] + bench_settings["warmup"]
        _describe(benchmark, path, name, "torch", "fp32", 2, bench_settings, load)
        _breakdown(bench_results, name, path, bench_settings["breakdown_frames"])
    finally:
        path.close()


def _parity(reference: ReferencePath, folder, video, bench_results: dict) -> None:
    """Informational: with the export's seed the reference has the runtime's weights, so both score the
    same frame alike; this shows the two paths do the same work (it does not fail the run)."""
    import cv2

    from cookstate.runtime.towers.framepath import Model
    from cookstate.runtime.towers.preprocess import Region

    capture = cv2.VideoCapture(str(video))
    ok, frame = capture.read()
    capture.release()
    assert ok
    runtime = Model(folder, precision="fp32", threads=2)
    regions = [Region(n, *box) for n, box in region_boxes()]
    mine = runtime.encode(frame, regions).copy()
    theirs = reference.encode_frame(frame)
    text = folder_text_embeddings(folder)
    p_runtime = runtime.score_embeddings(mine, PROMPTS, [r.name for r in regions]).p_pos
    logits = reference.logit_scale * theirs @ reference.text.numpy().T
    pairs = logits.reshape(len(regions), len(PROMPTS), 2)
    p_reference = np.exp(pairs[..., 0]) / np.exp(pairs).sum(-1)
    bench_results["reference_check"] = {
        "same_weights": bool(np.max(np.abs(text - reference.text.numpy())) < 1e-4),
        "max_abs_text_embedding_diff": float(np.max(np.abs(text - reference.text.numpy()))),
        "max_abs_image_embedding_diff": float(np.max(np.abs(mine - theirs))),
        "max_abs_p_pos_diff": float(np.max(np.abs(p_runtime - p_reference))),
    }


def test_paired_speedup(bench_model, bench_video, bench_settings, bench_results):
    """Cross-check of the speed-up on a shared machine: runtime int8 (2 threads) and the torch
    reference take turns frame by frame, so bursts of other load hit both alike. Reported next to
    the official speed-up (ratio of the pytest-benchmark medians above), never asserted."""
    import time

    frames = max(10, bench_settings["frames"] // 2)
    runtime = RuntimePath(bench_model, bench_video, "int8", 2)
    reference = ReferencePath(bench_video, threads=2)
    mine, theirs = [], []
    try:
        for index in range(bench_settings["warmup"] + frames):
            start = time.perf_counter()
            runtime.step()
            middle = time.perf_counter()
            reference.step()
            end = time.perf_counter()
            if index >= bench_settings["warmup"]:
                mine.append((middle - start) * 1e3)
                theirs.append((end - middle) * 1e3)
    finally:
        runtime.close()
        reference.close()
    bench_results["paired_speedup"] = {
        "frames": frames,
        "runtime_int8_2t_median_ms": round(statistics.median(mine), 3),
        "torch_median_ms": round(statistics.median(theirs), 3),
        "speedup_of_medians": round(statistics.median(theirs) / statistics.median(mine), 2),
        "median_of_pair_ratios": round(statistics.median(t / m for t, m in zip(theirs, mine)), 2),
    }
