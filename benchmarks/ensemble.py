"""What a weighted prompt ensemble costs (issue 38): `cookstate tune`, and an ensemble's per-sample cost on the robot.

    python -m benchmarks.ensemble [--pairs 20] [--references 4] [--frames 40] [--rounds 3] [--passes 5]

1. `cookstate tune` over `--pairs` candidate pairs (2 x pairs sentences) on `--references` stored 5-minute runs
   (3000 samples at 10 Hz, 2 regions, the random-weight ViT-B-32's 512-d embeddings), each a fresh process:
   - cold: an empty sentence cache (COOKSTATE_CACHE_DIR a new folder), every sentence through the text tower;
   - cached: the same command again, every sentence from that cache (median of `--rounds`).
   The runs are built (with the project's own writers) so that two candidate pairs carry a planted step at each
   run's annotated time and the others noise or a drift, as tests/test_tune.py does: CMA-ES then meets a signal
   to find, and stops when it would on a real one. Goals: <= 60 s cold, <= 10 s cached.
2. Per sample on the robot: `Watcher.feed` of the benchmark video's frames (decode excluded) with one pair's
   recogniser against one `--pairs`-pair ensemble's, on the same 2 regions, the two watchers fed each frame in
   turns (which goes first alternates), `--passes` passes; medians and their ratio (goal: within 5 %), and the
   median of each frame's two feeds' difference (robust to the load drifting between frames). Beside
   it the parts that differ: scoring 1 pair against `--pairs` pairs on a frame's 2 regions, and the ensemble's
   weighting of one frame (Ensemble.degrees).
Random weights: speed only. The machine may be shared: the load average is printed beside every figure, and
only the ratios measured in this one run compare.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from .lab import FIVE_MINUTES, REGIONS, _private_cache

RATE_HZ = 10.0
PLANTED = 2  # candidate pairs that carry the step; the rest carry noise or a drift


def _load() -> float:
    return round(os.getloadavg()[0], 2)


def candidates_file(path: Path, pairs: int, tag: str) -> Path:
    """`pairs` candidate pairs in select's TOML shape (planted:pN first, then noise:pN and drift:pN); `tag` makes
    their sentences new to any cache."""
    lines = ["[planted]"]
    kinds = ["planted"] * PLANTED + ["noise", "drift"] * pairs
    for kind in ("planted", "noise", "drift"):
        if kind != "planted":
            lines.append(f"[{kind}]")
        for i in (i for i, k in enumerate(kinds[:pairs]) if k == kind):
            lines.append(
                f'p{i} = {{ positive = "A pan, {kind} {tag} state {i}", negative = "A cold pan, {kind} {tag} {i}" }}'
            )
    path.write_text("\n".join(lines) + "\n")
    return path


def planted_run(template: dict, sentences: np.ndarray, kinds: list[str], folder: Path, annotated: float, seed: int):
    """A stored 5-minute run whose region embeddings have chosen cosines with every candidate sentence (a dual
    basis of the sentence embeddings): the planted pairs' positives rise and negatives fall at `annotated`, the
    noise pairs' positives jitter, the drift pairs' positives ramp. Both regions hold the same vectors."""
    from cookstate.runtime.stored.embeddingfile import EMBEDDINGS, EmbeddingsWriter
    from cookstate.runtime.stored.runrecord import RUN_META, RunRecord, embeddings_record
    from cookstate.runtime.stored.seriescsv import SERIES, SeriesWriter

    rng = np.random.default_rng(seed)
    t = np.round(np.arange(FIVE_MINUTES) / RATE_HZ, 6)
    step = 1.0 / (1.0 + np.exp(-(t - annotated) / 5.0))
    wanted = np.zeros((len(t), len(sentences)))  # [sample, sentence], sentences pos_0, neg_0, pos_1, ...
    for k, kind in enumerate(kinds):
        if kind == "planted":
            wanted[:, 2 * k] += 0.02 * step
            wanted[:, 2 * k + 1] -= 0.02 * step
        elif kind == "noise":
            wanted[:, 2 * k] += 0.02 * rng.normal(size=len(t))
        else:
            wanted[:, 2 * k] += 0.04 * t / t[-1]
    wanted += 0.002 * rng.normal(size=wanted.shape)
    dual = np.linalg.pinv(sentences)
    base = rng.normal(size=sentences.shape[1])
    base -= dual @ (sentences @ base)  # orthogonal to every sentence: it sets the norm, not a cosine
    # the random tower's sentences are alike, so their dual basis is long: the planted changes are scaled down
    # until a unit vector has them (the tuner's objective does not depend on the scale of its series)
    amplitude = 1.0
    while True:
        vectors = (dual @ (0.05 + amplitude * wanted).T).T
        spare = np.sqrt(np.maximum(1.0 - (vectors**2).sum(axis=1), 0.0))
        if spare.min() > 0.1:
            break
        amplitude /= 2
        if amplitude < 1e-4:
            raise RuntimeError("the planted cosines need a unit vector: fewer or less alike candidate sentences")
    vectors += spare[:, None] * (base / np.linalg.norm(base))[None, :]
    folder.mkdir()
    regions = list(REGIONS)
    writer = EmbeddingsWriter(folder / EMBEDDINGS, len(regions), sentences.shape[1])
    for vector in vectors.astype(np.float32):
        writer.write(np.repeat(vector[None, :], len(regions), axis=0))
    writer.close()
    with SeriesWriter(folder / SERIES) as series:  # a placeholder series: Embeddings.load reads its times
        half = np.full((len(t), len(regions), 1), 0.5)
        series.write_series(t, regions, ["placeholder"], half, half)
    meta = dict(template)
    meta |= {"samples": len(t), "rate_hz": RATE_HZ, "regions": {n: list(b) for n, b in REGIONS.items()}}
    meta |= {"prompts": {}, "embeddings": embeddings_record(regions, sentences.shape[1]) | writer.written()}
    meta |= {"status": "complete"}
    meta.pop("events", None)
    RunRecord.from_meta(meta, folder / RUN_META).write(folder)  # through the one run.json parser
    return folder


def _tune(command: list[str], cache: Path) -> tuple[float, str]:
    env = {**os.environ, "COOKSTATE_CACHE_DIR": str(cache)}
    started = time.perf_counter()
    done = subprocess.run(command, capture_output=True, text=True, env=env, check=False)
    wall = time.perf_counter() - started
    if done.returncode != 0:
        raise RuntimeError(f"{' '.join(command[:6])} ... failed ({done.returncode}):\n{done.stderr[-3000:]}")
    return wall, done.stderr


def tune_costs(model_folder: Path, template: dict, folder: Path, pairs: int, references: int, rounds: int) -> dict:
    """Part 1 (see the module's docstring)."""
    import tomllib

    from cookstate.runtime.towers.scoring import TextSide

    tag = f"{os.getpid()}-{time.time_ns()}"  # never seen by any cache
    path = candidates_file(folder / "candidates.toml", pairs, tag)
    table = tomllib.loads(path.read_text())
    names = [(kind, style) for kind, styles in table.items() for style in styles]
    kinds = [kind for kind, _ in names]
    text = TextSide.open(model_folder)
    with _private_cache(folder / "planting-cache"):  # the sentences the runs are built from: not tune's cache
        sentences = text.embed_sentences([table[k][s][role] for k, s in names for role in ("positive", "negative")])
    annotated = [100.0 + 40.0 * (n % 4) + 7.0 * (n // 4) for n in range(references)]
    runs = [planted_run(template, sentences, kinds, folder / f"ref-{n}", at, seed=n) for n, at in enumerate(annotated)]
    ats = [a for run, at in zip(runs, annotated) for a in ("--at", f"{run}={at}")]
    out = folder / "ensemble.json"
    command = [sys.executable, "-m", "cookstate.cli", "tune", *map(str, runs), "--prompts", str(path), *ats]
    command += ["--model", str(model_folder), "--out", str(out)]
    python_only = statistics.median(_tune([sys.executable, "-c", "pass"], folder)[0] for _ in range(3))
    cache = folder / "tune-cache"  # empty: the cold run embeds every sentence
    load_cold = _load()
    cold, said = _tune(command, cache)
    if f"embedded {2 * pairs} new sentences" not in said:
        raise RuntimeError(f"the cold tune did not embed every sentence: {said[-2000:]}")
    first = out.read_bytes()
    load_cached = _load()
    cached_walls = []
    for _ in range(rounds):
        wall, said = _tune(command, cache)
        if f"{2 * pairs} sentences from the sentence cache" not in said:
            raise RuntimeError(f"the cached tune embedded sentences: {said[-2000:]}")
        cached_walls.append(wall)
    recognizer = json.loads(out.read_text())
    top = sorted(recognizer["ensemble"], key=lambda m: -(m["w_positive"] + m["w_negative"]))[:PLANTED]
    return {
        "pairs": pairs,
        "sentences": 2 * pairs,
        "references": references,
        "samples_per_reference": FIVE_MINUTES,
        "regions": len(REGIONS),
        "python_startup_s": round(python_only, 3),
        "cold_s": round(cold, 2),
        "load_cold": load_cold,
        "cached_s": round(statistics.median(cached_walls), 2),
        "cached_rounds": rounds,
        "load_cached": [load_cached, _load()],
        "same_file_each_time": out.read_bytes() == first,
        "planted_first": sorted(m["prompt"] for m in top) == [f"planted:p{i}" for i in range(PLANTED)],
    }


def per_sample_costs(model_folder: Path, video: Path, pairs: int, frames: int, passes: int) -> dict:
    """Part 2 (see the module's docstring)."""
    from cookstate.runtime.frames.sources import open_source
    from cookstate.runtime.method.ensemble import Ensemble
    from cookstate.runtime.method.recognizer import Recognizer, Watcher
    from cookstate.runtime.towers.framepath import Model
    from cookstate.runtime.towers.preprocess import Region

    model = Model(model_folder, precision="int8", threads=2)
    regions = [Region(name, *box) for name, box in REGIONS.items()]
    with open_source(video, RATE_HZ) as source:
        decoded = [sampled.image for sampled in source.frames()][:frames]
    members = [
        {"prompt": f"lab:p{i}", "positive": f"A pot of water, state {i}", "negative": f"A cold pot, state {i}"}
        | {"w_positive": 1.0 / pairs, "w_negative": 1.0 / pairs}
        for i in range(pairs)
    ]
    ensemble = Ensemble.from_json(members)
    never = 2.0  # a threshold no degree reaches: every frame is a whole update
    single = Recognizer(threshold=never, region="entire", prompt="melting:b", box=list(REGIONS["entire"]))
    weighted = Recognizer(threshold=never, region="entire", ensemble=ensemble, box=list(REGIONS["entire"]))
    watchers = {"pair": Watcher(model, [single], regions), "ensemble": Watcher(model, [weighted], regions)}
    for watcher in watchers.values():  # warm-up: the sessions' first runs, the sentence matrices
        watcher.feed(0.0, decoded[0])
    times: dict[str, list[float]] = {name: [] for name in watchers}
    load_before = _load()
    for number in range(passes * len(decoded)):
        frame = decoded[number % len(decoded)]
        order = list(watchers) if number % 2 == 0 else list(watchers)[::-1]
        for name in order:
            started = time.perf_counter()
            watchers[name].feed(number / RATE_HZ, frame)
            times[name].append(time.perf_counter() - started)
    load_after = _load()
    pair_ms, ensemble_ms = (1000 * statistics.median(times[n]) for n in ("pair", "ensemble"))
    # each frame's two feeds back to back: their difference is robust to the load drifting between frames
    paired_ms = 1000 * statistics.median(e - p for e, p in zip(times["ensemble"], times["pair"]))
    embeddings = model.encode(decoded[0], regions)
    names = [r.name for r in regions]
    scoring = {}
    for label, prompts in (("pair", ["melting:b"]), ("ensemble", ensemble.pairs)):
        model.prompt_matrix(prompts)
        laps = []
        for _ in range(2000):
            started = time.perf_counter()
            model.score_embeddings(embeddings, prompts, names)
            laps.append(time.perf_counter() - started)
        scoring[label] = round(1e6 * statistics.median(laps), 1)
    scores = model.score_embeddings(embeddings, ensemble.pairs, names)
    laps = []
    for _ in range(2000):
        started = time.perf_counter()
        ensemble.degrees(scores.cos_pos[0, :], scores.cos_neg[0, :], model.logit_scale)
        laps.append(time.perf_counter() - started)
    return {
        "pairs": pairs,
        "regions": len(regions),
        "precision": model.precision,
        "threads": 2,
        "frames": len(decoded),
        "passes": passes,
        "pair_ms": round(pair_ms, 2),
        "ensemble_ms": round(ensemble_ms, 2),
        "ensemble_over_pair_percent": round(100 * (ensemble_ms - pair_ms) / pair_ms, 2),
        "paired_difference_ms": round(paired_ms, 3),
        "paired_difference_percent": round(100 * paired_ms / pair_ms, 2),
        "load": [load_before, load_after],
        "scoring_us": scoring,
        "weighting_us": round(1e6 * statistics.median(laps), 1),
    }


def _template(model_folder: Path, video: Path, folder: Path) -> dict:
    """run.json of a short real run on the 2 regions: what a stored run records beside its embeddings."""
    from cookstate.runtime.frames.sources import open_source
    from cookstate.runtime.stored.recording import record_series
    from cookstate.runtime.towers.framepath import Model
    from cookstate.runtime.towers.preprocess import Region

    model = Model(model_folder, precision="int8", threads=2)
    with open_source(video, RATE_HZ) as source:
        result = record_series(model, source, [Region(n, *b) for n, b in REGIONS.items()], ["melting:b"], folder)
    assert result.status == "complete", result.error
    return json.loads((folder / "run.json").read_text())


def markdown(result: dict) -> str:
    tune, sample = result["tune"], result["per_sample"]
    refs = (
        f"{tune['references']} stored 5-min runs ({tune['samples_per_reference']} samples, {tune['regions']} regions)"
    )
    return "\n".join(
        [
            "## Weighted ensembles (random weights: speed only)",
            "",
            f"{result['machine']['cpu']}, {result['machine']['cores_usable']} cores usable, {result['date']}",
            "",
            "| measure | value | load (1-min) | goal |",
            "|---|---:|---|---|",
            f"| `cookstate tune`, {tune['sentences']} sentences ({tune['pairs']} pairs) on {refs}, cold | "
            f"{tune['cold_s']} s | {tune['load_cold']} | ≤ 60 s |",
            f"| the same, sentences cached (median of {tune['cached_rounds']}) | {tune['cached_s']} s | "
            f"{' → '.join(map(str, tune['load_cached']))} | ≤ 10 s |",
            f"| Python's own start-up, in each wall time above | {tune['python_startup_s']} s | | |",
            f"| `Watcher.feed` per sample, {sample['precision']} {sample['threads']} threads, {sample['regions']} "
            f"regions: 1 pair / {sample['pairs']}-pair ensemble (in turns, medians of {sample['passes']} x "
            f"{sample['frames']} frames) | {sample['pair_ms']} / {sample['ensemble_ms']} ms "
            f"({sample['ensemble_over_pair_percent']:+.2f} %) | {' → '.join(map(str, sample['load']))} | ≤ 5 % |",
            f"| the same, median of each frame's difference (ensemble − pair, fed back to back) | "
            f"{sample['paired_difference_ms']} ms ({sample['paired_difference_percent']:+.2f} %) | | ≤ 5 % |",
            f"| scoring a frame's {sample['regions']} regions: 1 pair / {sample['pairs']} pairs | "
            f"{sample['scoring_us']['pair']} / {sample['scoring_us']['ensemble']} µs | | |",
            f"| the ensemble's weighting of one frame (`Ensemble.degrees`) | {sample['weighting_us']} µs | | |",
            "",
            f"planted pairs weighted most (positive + negative): {tune['planted_first']}; the same file every time: "
            f"{tune['same_file_each_time']}",
            "",
        ]
    )


def ensemble_costs(
    model_folder: Path, video: Path, pairs: int = 20, references: int = 4, frames: int = 40, rounds: int = 3,
    passes: int = 5,
) -> dict:  # fmt: skip
    """Both parts (see the module's docstring), with the machine and the date: what main prints, and what the
    suite's summary carries (benchmarks/test_ensemble.py)."""
    from .environment import machine_info

    result: dict = {"model": str(model_folder), "machine": machine_info()}
    result["date"] = time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime())
    with tempfile.TemporaryDirectory(prefix="cookstate-ensemble-") as tmp, _private_cache(Path(tmp) / "cache"):
        folder = Path(tmp)
        template = _template(model_folder, video, folder / "template")
        result["per_sample"] = per_sample_costs(model_folder, video, pairs, frames, passes)
        result["tune"] = tune_costs(model_folder, template, folder, pairs, references, rounds)
    return result


def main(argv: list[str] | None = None) -> int:
    from .assets import cache_dir, ensure_model, ensure_video

    parser = argparse.ArgumentParser(prog="python -m benchmarks.ensemble", description=__doc__)
    parser.add_argument("--pairs", type=int, default=20, help="candidate pairs / ensemble members (default 20)")
    parser.add_argument("--references", type=int, default=4, help="stored 5-minute runs to tune on (default 4)")
    parser.add_argument("--frames", type=int, default=40, help="video frames fed per round (default 40)")
    parser.add_argument("--rounds", type=int, default=3, help="cached tunes (default 3)")
    parser.add_argument("--passes", type=int, default=5, help="passes over the frames (default 5)")
    args = parser.parse_args(argv)
    model_folder, _ = ensure_model(cache_dir())
    video = ensure_video(args.frames, cache_dir())
    result = ensemble_costs(model_folder, video, args.pairs, args.references, args.frames, args.rounds, args.passes)
    print(json.dumps(result, indent=2))
    print(markdown(result))
    return 0


if __name__ == "__main__":
    sys.exit(main())
