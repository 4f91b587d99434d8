"""The prompt lab's costs: what `run` pays to keep its embeddings, and how fast new sentences are tried.

    python -m benchmarks.lab [--pairs 200] [--big-pairs 1000] [--seconds 30] [--only-sentences]
                                                              # standalone; the suite runs it too (test_lab.py)

1. `run` with embeddings on vs off: the same int8 two-region, four-change run over the benchmark video, the two
   taking turns (3 rounds each), samples per second compared within this run.
2. A 5-minute, 2-region stored run at 10 Hz (3000 samples): the benchmark video's real embeddings, repeated
   to 3000 samples (scoring cost depends on the array's size, not its values). On it:
   - `cookstate rescore RUN --prompts paper.toml` (the paper's 16 pairs) as a fresh process, wall time beyond
     Python's own start-up (`python -c pass`, measured beside it); median of 3;
   - scoring alone (TextSide.score_embeddings) per pair, median of 20;
3. New sentences, each a fresh `cookstate select` process on 4 such stored runs (each the real embeddings
   rolled by another offset), with a sentence cache of its own (COOKSTATE_CACHE_DIR in a temporary folder):
   - N new pairs (default 200) cold: every sentence through the text tower; then warm: the same command in a
     new process, every sentence from the cache (goals: <= 20 s cold, <= 2 s warm);
   - one new pair on one 5-minute run, warm (its sentences cached by a first call): median of 3 (<= 0.5 s);
   - M pairs (default 1000) cold, peak RSS of the process (<= 1 GB);
   - the same N new pairs cold with `--text-int8` (the int8 text tower screens, fp32 ranks the best again);
   - the text tower alone, fp32 and int8: sentences per second at 1 and 2 threads (96 new sentences, 32 in
     the short form of CI, after one batch).
Random weights: speed only.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import os
import statistics
import subprocess
import sys
import tempfile
import time
from contextlib import contextmanager
from pathlib import Path

import numpy as np

from .framepath import PROMPTS

REGIONS = {"entire": (80, 60, 480, 360), "contents": (150, 130, 340, 220)}
FIVE_MINUTES = 3000  # samples at 10 Hz


def _run_rate(model, video: Path, out: Path, store: bool) -> float:
    from cookstate.runtime.frames.sources import open_source
    from cookstate.runtime.stored.recording import record_series
    from cookstate.runtime.towers.preprocess import Region

    regions = [Region(name, *box) for name, box in REGIONS.items()]
    with open_source(video, 10.0) as source:
        started = time.perf_counter()
        result = record_series(model, source, regions, PROMPTS, out, overwrite=True, store_embeddings=store)
        seconds = time.perf_counter() - started
    assert result.status == "complete", result.error
    return result.samples / seconds


def _five_minute_run(source_run: Path, folder: Path, name: str = "five", shift: int = 0) -> Path:
    """A 3000-sample stored run made of a real run's embeddings repeated (rolled by `shift` samples, so
    several such runs differ), written by rescore itself."""
    from cookstate.runtime.stored.embeddingfile import EMBEDDINGS, Embeddings
    from cookstate.runtime.stored.rescore import rescore
    from cookstate.runtime.towers.scoring import TextSide

    real = Embeddings.load(source_run)
    repeats = -(-FIVE_MINUTES // len(real.t))
    array = np.ascontiguousarray(np.roll(np.tile(real.array, (repeats, 1, 1))[:FIVE_MINUTES], shift, axis=0))
    scratch = folder / f"tiled-{name}"
    scratch.mkdir(parents=True)
    data = array.astype("<f4").tobytes()
    (scratch / EMBEDDINGS).write_bytes(data)
    # run.json records the embeddings file as written (length and sha256, checked where it is read): this one's
    written = {"bytes": len(data), "sha256": hashlib.sha256(data).hexdigest()}
    meta = {**real.meta, "samples": FIVE_MINUTES, "embeddings": {**real.meta["embeddings"], **written}}
    tiled = Embeddings(scratch, array, np.round(np.arange(FIVE_MINUTES) / 10.0, 6), real.regions, meta)
    text = TextSide.open(real.meta["model_dir"])
    rescore(tiled, text, PROMPTS, folder / name)
    return folder / name


def _median_wall(command: list[str], rounds: int = 3) -> float:
    times = []
    for _ in range(rounds):
        started = time.perf_counter()
        subprocess.run(command, check=True, capture_output=True)
        times.append(time.perf_counter() - started)
    return statistics.median(times)


# The child's own peak RSS is VmHWM (framepath._vm_hwm_mb): Linux carries the parent's high-water mark into a
# child's ru_maxrss, so ru_maxrss here read this benchmark process's ~2 GB (torch) once another benchmark had run.
MAX_RSS = """
import sys
from cookstate.cli import main
code = main(sys.argv[1:])
hwm = next(int(line.split()[1]) for line in open("/proc/self/status") if line.startswith("VmHWM:"))
print(f"maxrss_kb={hwm}", file=sys.stderr)
sys.exit(code)
"""


def _candidates_file(path: Path, pairs: int, tag: str) -> Path:
    """`pairs` new sentence pairs in paper.toml's shape; `tag` makes them new to any cache."""
    lines = ["[lab]"]
    for i in range(pairs):
        lines.append(
            f'p{i} = {{ positive = "A pot of water, {tag} state {i}", negative = "A cold pot, {tag} state {i}" }}'
        )
    path.write_text("\n".join(lines) + "\n")
    return path


def _select(args: list[str], cache: Path) -> tuple[float, int, str]:
    """Wall seconds, peak RSS (kB) and stderr of `cookstate select ARGS` as a new process with that cache."""
    env = {**os.environ, "COOKSTATE_CACHE_DIR": str(cache)}
    started = time.perf_counter()
    done = subprocess.run(
        [sys.executable, "-c", MAX_RSS, "select", *args], capture_output=True, text=True, env=env, check=False
    )
    wall = time.perf_counter() - started
    if done.returncode != 0:
        raise RuntimeError(f"select {' '.join(args)} failed:\n{done.stderr[-3000:]}")
    rss = int(done.stderr.rsplit("maxrss_kb=", 1)[1].split()[0])
    return wall, rss, done.stderr


def _tower_rate(model_folder: Path, threads: int, precision: str = "fp32", sentences: int = 96) -> dict:
    """Sentences per second through the text tower alone (wall and CPU), loaded and warmed by one batch first;
    `precision` "int8" is the int8 graph where it holds on this CPU (the record says which ran)."""
    from cookstate.runtime.towers.manifest import read_manifest
    from cookstate.runtime.towers.texttower import TEXT_BATCH, TextEncoder, choose_text_tower

    manifest = read_manifest(model_folder)
    choice = choose_text_tower(model_folder, manifest, precision, threads)
    encoder = TextEncoder(model_folder, manifest, threads, choice)
    encoder.encode([f"warm-up sentence {i}" for i in range(TEXT_BATCH)])
    batch = [f"A pot at {threads}-thread {precision} state {i}" for i in range(sentences)]
    started, cpu = time.perf_counter(), time.process_time()
    for first in range(0, sentences, TEXT_BATCH):
        encoder.encode(batch[first : first + TEXT_BATCH])
    wall, cpu = time.perf_counter() - started, time.process_time() - cpu
    return {
        "sentences_per_s": round(sentences / wall, 1),
        "cpu_ms_per_sentence": round(1000 * cpu / sentences, 1),
        "ran": choice.precision,
    }


def sentence_goals(model_folder: Path, runs: list[Path], folder: Path, pairs: int, big_pairs: int) -> dict:
    """Part 3 (see the module's docstring): the issue's goals for new sentences, each in a new process."""
    tag = f"{os.getpid()}-{time.time_ns()}"  # never seen by any cache
    load_before = os.getloadavg()[0]
    refs = [str(run) for run in runs]
    python_only = _median_wall([sys.executable, "-c", "pass"])
    small = _candidates_file(folder / "lab-small.toml", pairs, f"s{tag}")
    cache = folder / "sentence-cache"
    cold, cold_rss, said = _select([*refs, "--prompts", str(small), "--top", "10"], cache)
    if f"embedded {2 * pairs} new sentences" not in said:
        raise RuntimeError(f"the cold select did not embed every sentence: {said[-2000:]}")
    warm, warm_rss, said = _select([*refs, "--prompts", str(small), "--top", "10"], cache)
    if f"{2 * pairs} sentences from the sentence cache" not in said:
        raise RuntimeError(f"the warm select did not find every sentence in the cache: {said[-2000:]}")
    pair = ["--positive", f"Water at a rolling boil {tag}", "--negative", f"Water standing still {tag}"]
    _select([refs[0], *pair], cache)  # embeds the pair's two sentences
    one_pair = statistics.median(_select([refs[0], *pair], cache)[0] for _ in range(3))
    tower_sentences = min(96, max(32, 2 * pairs))  # the tower alone: 96 sentences, 32 in the short form (CI)
    screened = _candidates_file(folder / "lab-screened.toml", pairs, f"i{tag}")
    screen_args = [*refs, "--prompts", str(screened), "--top", "10", "--text-int8"]
    screened_cold, _, said = _select(screen_args, folder / "screen-cache")
    int8_ran = f"embedded {2 * pairs} new sentences with the int8 text tower" in said
    confirmed = int(said.split("--text-int8: ", 1)[1].split()[0]) if "--text-int8: " in said else None
    big = _candidates_file(folder / "lab-big.toml", big_pairs, f"b{tag}")
    big_wall, big_rss, _ = _select([*refs, "--prompts", str(big), "--top", "10"], folder / "big-cache")
    return {
        # other processes' load on this machine's cores, before and after: what the wall times shared
        "load_average_1min": [round(load_before, 2), round(os.getloadavg()[0], 2)],
        "references": len(runs),
        "samples_per_reference": FIVE_MINUTES,
        "python_startup_s": round(python_only, 3),
        "pairs": pairs,
        "cold_s": round(cold, 2),
        "cold_ms_per_sentence": round(1000 * cold / (2 * pairs), 1),
        "warm_s": round(warm, 3),
        "cold_rss_mb": round(cold_rss / 1024, 1),
        "warm_rss_mb": round(warm_rss / 1024, 1),
        "one_pair_warm_s": round(one_pair, 3),
        "big_pairs": big_pairs,
        "big_cold_s": round(big_wall, 1),
        "big_rss_mb": round(big_rss / 1024, 1),
        # select --text-int8: every sentence through the int8 text tower, the best re-ranked with fp32
        "screened_cold_s": round(screened_cold, 2),
        "screened_int8_ran": int8_ran,
        "screened_confirmed_pairs": confirmed,  # ranked again with fp32 (the rest could not reach the top 10)
        "tower": {
            p: {str(n): _tower_rate(model_folder, n, p, tower_sentences) for n in (1, 2)} for p in ("fp32", "int8")
        },
        "tower_sentences": tower_sentences,
    }


@contextmanager
def _private_cache(folder: Path):
    """This process's sentence cache in `folder`: the in-process figures are of the text tower, and the
    user's own cache (~/.cache/cookstate) is neither read nor filled."""
    before = os.environ.get("COOKSTATE_CACHE_DIR")
    os.environ["COOKSTATE_CACHE_DIR"] = str(folder)
    try:
        yield
    finally:
        if before is None:
            del os.environ["COOKSTATE_CACHE_DIR"]
        else:
            os.environ["COOKSTATE_CACHE_DIR"] = before


def lab(model_folder: Path, video: Path, pairs: int = 200, big_pairs: int = 1000, only_sentences: bool = False) -> dict:
    from cookstate.embeddings import PAPER_PROMPTS
    from cookstate.runtime.stored.embeddingfile import Embeddings
    from cookstate.runtime.stored.rescore import candidates_from_files, rank_candidates
    from cookstate.runtime.towers.framepath import Model
    from cookstate.runtime.towers.prompts import PromptPair
    from cookstate.runtime.towers.scoring import TextSide

    from .environment import machine_info

    result: dict = {"model": str(model_folder), "video": str(video), "machine": machine_info()}
    result["date"] = time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime())
    with tempfile.TemporaryDirectory(prefix="cookstate-lab-") as tmp, _private_cache(Path(tmp) / "cache"):
        folder = Path(tmp)
        model = Model(model_folder, precision="int8", threads=1)
        if only_sentences:
            _run_rate(model, video, folder / "run-on", store=True)
            runs = [_five_minute_run(folder / "run-on", folder, f"five-{k}", 250 * k) for k in range(4)]
            result["sentences"] = sentence_goals(model_folder, runs, folder, pairs, big_pairs)
            return result
        rates: dict[str, list[float]] = {"on": [], "off": []}
        for _ in range(3):
            for mode in ("on", "off"):
                rates[mode].append(_run_rate(model, video, folder / f"run-{mode}", store=mode == "on"))
        on, off = statistics.median(rates["on"]), statistics.median(rates["off"])
        result["run"] = {
            "samples_per_s_embeddings_on": round(on, 2),
            "samples_per_s_embeddings_off": round(off, 2),
            "cost_percent": round(100 * (off - on) / off, 2),
            "rounds": 3,
        }
        five = _five_minute_run(folder / "run-on", folder)
        size = (five / "embeddings.f32").stat().st_size
        python_only = _median_wall([sys.executable, "-c", "pass"])
        command = [sys.executable, "-m", "cookstate.cli", "rescore", str(five), "--prompts", str(PAPER_PROMPTS)]
        wall = _median_wall([*command, "--out", str(folder / "again"), "--overwrite"])
        text = TextSide.open(model_folder)
        stored = Embeddings.load(five)
        paper = candidates_from_files([PAPER_PROMPTS])
        text.prompt_matrix(paper)  # cached, as in the command after its first pair
        scoring = []
        for _ in range(20):
            started = time.perf_counter()
            text.score_embeddings(stored.array, stored.regions, paper)
            scoring.append(time.perf_counter() - started)
        result["rescore"] = {
            "samples": FIVE_MINUTES,
            "regions": len(stored.regions),
            "pairs": len(paper),
            "embeddings_mb": round(size / 1e6, 2),
            "command_wall_s": round(wall, 3),
            "python_startup_s": round(python_only, 3),
            "beyond_python_s": round(wall - python_only, 3),
            "scoring_ms_per_pair": round(1000 * statistics.median(scoring) / len(paper), 3),
        }
        fresh = [PromptPair(f"lab:p{i}", f"A pot of water, state {i}", f"A cold pot, state {i}") for i in range(pairs)]
        started = time.perf_counter()
        text.prompt_matrix(fresh)
        embedded = time.perf_counter() - started
        started = time.perf_counter()
        rows = rank_candidates([stored], text, fresh)
        ranked = time.perf_counter() - started
        result["new_sentences"] = {
            "pairs": pairs,
            "sentences": 2 * pairs,
            "text_tower_s": round(embedded, 2),
            "ms_per_sentence": round(1000 * embedded / (2 * pairs), 1),
            "rank_s": round(ranked, 3),
            "total_s": round(embedded + ranked, 2),
            "ranked_rows": len(rows),
        }
        runs = [five, *(_five_minute_run(folder / "run-on", folder, f"five-{k}", 250 * k) for k in range(1, 4))]
        result["sentences"] = sentence_goals(model_folder, runs, folder, pairs, big_pairs)
    return result


def sentences_markdown(new: dict) -> list[str]:
    tower = new["tower"]

    def rates(precision: str) -> str:
        one, two = tower[precision]["1"], tower[precision]["2"]
        ran = "" if one["ran"] == precision else f" (ran {one['ran']}: int8 did not hold on this CPU)"
        return (
            f"{one['sentences_per_s']} / {two['sentences_per_s']} ({one['cpu_ms_per_sentence']} / "
            f"{two['cpu_ms_per_sentence']} CPU-ms a sentence){ran}"
        )

    refs = f"{new['references']} stored 5-min runs"
    screened = "" if new["screened_int8_ran"] else " (the int8 text tower did not hold here: fp32 ranked all)"
    return [
        f"| {new['pairs']} new pairs on {refs}, cold (`select`, a new process, every sentence through the "
        f"text tower) | {new['cold_s']} s ({new['cold_ms_per_sentence']} ms a sentence) | ≤ 20 s |",
        f"| the same with `--text-int8` (int8 screen, the best ranked again with fp32), cold | "
        f"{new['screened_cold_s']} s ({new['screened_confirmed_pairs']} pairs ranked again with fp32){screened} | "
        "≤ 20 s |",
        f"| the same, warm (a new process, every sentence from the sentence cache) | {new['warm_s']} s | ≤ 2 s |",
        f"| one new pair on one 5-min run, warm (`select --positive --negative`) | {new['one_pair_warm_s']} s "
        "| ≤ 0.5 s |",
        f"| {new['big_pairs']} new pairs on {refs}, cold: peak RSS (wall) | {new['big_rss_mb']} MB "
        f"({new['big_cold_s']} s) | ≤ 1 GB |",
        f"| fp32 text tower alone, sentences/s at 1 / 2 threads | {rates('fp32')} | |",
        f"| int8 text tower alone (one sentence a run), sentences/s at 1 / 2 threads | {rates('int8')} | |",
        f"| Python's own start-up, in each wall time above | {new['python_startup_s']} s | |",
        f"| machine load (1-min average) before / after | {' / '.join(map(str, new.get('load_average_1min', [])))} | |",
    ]


def markdown(result: dict) -> str:
    header = [
        "## Prompt lab (random weights: speed only)",
        "",
        f"{result['machine']['cpu']}, {result['machine']['cores_usable']} cores usable, {result['date']}",
        "",
        "| measure | value | goal |",
        "|---|---:|---|",
    ]
    if "run" not in result:  # --only-sentences
        return "\n".join([*header, *sentences_markdown(result["sentences"]), ""])
    run, re, new = result["run"], result["rescore"], result["new_sentences"]
    return "\n".join(
        [
            *header,
            f"| `run` int8 2 regions, embeddings on / off (samples/s) | {run['samples_per_s_embeddings_on']} / "
            f"{run['samples_per_s_embeddings_off']} ({run['cost_percent']:+.2f} % cost) | ≤ 2 % |",
            f"| stored 5-min run: {re['samples']} samples × {re['regions']} regions | {re['embeddings_mb']} MB | |",
            f"| `cookstate rescore` of the paper's {re['pairs']} pairs, wall beyond Python's start-up | "
            f"{re['beyond_python_s']} s (wall {re['command_wall_s']} s, Python {re['python_startup_s']} s) | ≤ 0.5 s |",
            f"| scoring alone, per pair ({re['samples']} samples) | {re['scoring_ms_per_pair']} ms | ≤ 1 ms |",
            f"| {new['pairs']} new pairs: text tower | {new['text_tower_s']} s ({new['ms_per_sentence']} ms per "
            f"sentence), ranked in {new['rank_s']} s | ≤ 60 s total |",
            *sentences_markdown(result["sentences"]),
            "",
        ]
    )


def main(argv: list[str] | None = None) -> int:
    from .assets import cache_dir, ensure_model, ensure_video

    parser = argparse.ArgumentParser(prog="python -m benchmarks.lab", description=__doc__)
    parser.add_argument("--pairs", type=int, default=200, help="new sentence pairs to embed and rank (default 200)")
    parser.add_argument("--big-pairs", type=int, default=1000, help="new pairs of the memory goal (default 1000)")
    parser.add_argument("--seconds", type=int, default=30, help="seconds of the benchmark video (10 fps)")
    parser.add_argument(
        "--only-sentences", action="store_true", help="part 3 only: new sentences, cold and warm, RSS, tower rate"
    )
    args = parser.parse_args(argv)
    folder, _ = ensure_model(cache_dir())
    video = ensure_video(args.seconds * 10, cache_dir())
    result = lab(folder, video, args.pairs, args.big_pairs, args.only_sentences)
    print(json.dumps(result, indent=2))
    print(markdown(result))
    return 0


if __name__ == "__main__":
    sys.exit(main())
