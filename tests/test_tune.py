"""`cookstate tune` on stored runs with a known answer: their embeddings are constructed (with the project's own
writers) so that two candidate pairs carry a planted step at each run's annotated time and the others carry
noise or a drift. Random-weight text tower: the sentences mean nothing; the planted directions are the point."""

from __future__ import annotations

import json
import signal
import subprocess
import sys
import time

import numpy as np
import pytest
from conftest import cli_in_process, make_video

from cookstate.runtime.method.recognizer import Recognizer
from cookstate.runtime.stored.embeddingfile import EMBEDDINGS, EmbeddingsWriter
from cookstate.runtime.stored.runrecord import RUN_META, RunRecord, embeddings_record
from cookstate.runtime.stored.seriescsv import SERIES, SeriesWriter
from cookstate.runtime.towers.scoring import TextSide

CANDIDATES = """
[planted]
one = { positive = "Butter melting into a golden pool", negative = "A solid block of cold butter" }
two = { positive = "Melted butter bubbling in the pan", negative = "Hard butter sitting in a pan" }
[noise]
one = { positive = "A red kitchen towel", negative = "A blue kitchen towel" }
two = { positive = "A wooden spoon on the left", negative = "A wooden spoon on the right" }
[drift]
one = { positive = "The room gets brighter", negative = "The room gets darker" }
two = { positive = "A camera slowly moving", negative = "A camera standing still" }
"""
PLANTED = ("planted:one", "planted:two")
ANNOTATED = {"a": 22.0, "b": 30.0, "c": 38.0, "d": 26.0}
SECONDS, RATE = 60.0, 10.0


def _planted_run(template: dict, text: TextSide, pairs: dict, folder, annotated: float, seed: int):
    """A stored run of 60 s at 10 Hz whose region's embedding is made to have chosen cosines with every candidate
    sentence (a dual basis of the 12 sentence embeddings): the planted pairs' positives rise and negatives fall at
    `annotated`, the noise pairs' positives jitter, the drift pairs' positives ramp; the rest is constant."""
    rng = np.random.default_rng(seed)
    t = np.arange(int(SECONDS * RATE)) / RATE
    names = list(pairs)
    sentences = text.embed_sentences([pairs[n][role] for n in names for role in ("positive", "negative")])
    dim = sentences.shape[1]
    step = 1.0 / (1.0 + np.exp(-(t - annotated) / 1.5))
    wanted = np.full((len(t), len(sentences)), 0.1)  # [sample, sentence]: the cosine each sentence is to have
    for k, name in enumerate(names):
        pos, neg = 2 * k, 2 * k + 1
        if name.startswith("planted"):
            wanted[:, pos] += 0.02 * step
            wanted[:, neg] -= 0.02 * step
        elif name.startswith("noise"):
            wanted[:, pos] += 0.02 * rng.normal(size=len(t))
        else:
            wanted[:, pos] += 0.04 * t / SECONDS
    wanted += 0.002 * rng.normal(size=wanted.shape)
    dual = np.linalg.pinv(sentences)  # [dim, sentence]: sentences @ (dual @ a) = a
    base = rng.normal(size=dim)
    base -= dual @ (sentences @ base)  # orthogonal to every sentence: it sets the norm, not a cosine
    vectors = (dual @ wanted.T).T
    spare = np.sqrt(np.maximum(1.0 - (vectors**2).sum(axis=1), 0.0))
    assert spare.min() > 0.1, "the wanted cosines need a unit vector"
    vectors += spare[:, None] * (base / np.linalg.norm(base))[None, :]  # unit norm, cosines as wanted
    folder.mkdir()
    writer = EmbeddingsWriter(folder / EMBEDDINGS, 1, dim)
    for vector in vectors.astype(np.float32):
        writer.write(vector[None, :])
    writer.close()
    with SeriesWriter(folder / SERIES) as series:  # one placeholder series: Embeddings.load reads its times
        zeros = np.full((len(t), 1, 1), 0.5)
        series.write_series(t, ["entire"], ["placeholder"], zeros, zeros)
    meta = dict(template)
    meta |= {"samples": len(t), "rate_hz": RATE, "regions": {"entire": [20, 10, 280, 220]}, "prompts": {}}
    meta |= {"embeddings": embeddings_record(["entire"], dim) | writer.written(), "status": "complete"}
    meta.pop("events", None)
    RunRecord.from_meta(meta, folder / RUN_META).write(folder)  # through the one run.json parser
    return folder


@pytest.fixture(scope="module")
def planted(tmp_path_factory, untrained_tiny_folder):
    folder = tmp_path_factory.mktemp("planted")
    video = make_video(folder / "v.avi", seconds=1.0, fps=10, seed=3)
    ran = cli_in_process("run", untrained_tiny_folder, video, "--region", "entire=20,10,280,220",
                         "--prompt", "melting:b", "--out", folder / "template")  # fmt: skip
    assert ran.returncode == 0, ran.stderr
    template = json.loads((folder / "template" / RUN_META).read_text())
    (folder / "candidates.toml").write_text(CANDIDATES)
    import tomllib

    pairs = {f"{c}:{s}": v for c, styles in tomllib.loads(CANDIDATES).items() for s, v in styles.items()}
    text = TextSide.open(untrained_tiny_folder)
    runs = {name: _planted_run(template, text, pairs, folder / name, at, seed) for seed, (name, at) in
            enumerate(ANNOTATED.items())}  # fmt: skip
    return {"folder": folder, "runs": runs, "candidates": folder / "candidates.toml"}


def _tune_args(planted, out, *extra):
    runs = planted["runs"]
    ats = [a for name, run in runs.items() for a in ("--at", f"{run}={ANNOTATED[name]}")]
    return ["tune", *map(str, runs.values()), "--prompts", str(planted["candidates"]), *ats, "--out", str(out), *extra]


def test_tune_puts_the_planted_pairs_first_and_does_no_worse_held_apart_than_the_best_pair(planted, tmp_path):
    result = cli_in_process(*_tune_args(planted, tmp_path / "e.json"))
    assert result.returncode == 0, result.stderr
    recognizer = Recognizer.load(tmp_path / "e.json")
    members = sorted(recognizer.ensemble.members, key=lambda m: -m.w_positive)
    assert {m.prompt for m in members[:2]} == set(PLANTED), members
    by_negative = sorted(recognizer.ensemble.members, key=lambda m: -m.w_negative)
    assert {m.prompt for m in by_negative[:2]} == set(PLANTED), by_negative
    rows = [line.split() for line in result.stdout.splitlines()[1:]]
    assert len(rows) == 4  # every recording held apart once
    for row in rows:
        held, single = float(row[3]), float(row[4])  # its Diff when held apart, and the best single pair's
        assert held <= single + 0.1, result.stdout
        assert held < 3.0, result.stdout  # the planted step is found on the recording it never saw
    assert "random weights" in result.stderr


def test_the_same_seed_gives_the_same_file_to_the_byte(planted, tmp_path):
    first = cli_in_process(*_tune_args(planted, tmp_path / "1.json", "--seed", "7"))
    second = cli_in_process(*_tune_args(planted, tmp_path / "2.json", "--seed", "7"))
    assert first.returncode == 0 and second.returncode == 0, first.stderr + second.stderr
    assert (tmp_path / "1.json").read_bytes() == (tmp_path / "2.json").read_bytes()


def test_a_missing_annotation_is_refused_naming_the_run(planted, tmp_path):
    args = _tune_args(planted, tmp_path / "e.json")
    first = str(planted["runs"]["a"])
    cut = args.index(f"{first}={ANNOTATED['a']}")
    result = cli_in_process(*args[: cut - 1], *args[cut + 1 :])
    assert result.returncode == 2 and f"none for {first}" in result.stderr and "Traceback" not in result.stderr


def test_ctrl_c_keeps_the_best_weights_so_far(planted, tmp_path):
    out = tmp_path / "stopped.json"
    code = f"import sys\nfrom cookstate.cli import main\nsys.exit(main({_tune_args(planted, out, '--generations', '1000000')!r}))"
    process = subprocess.Popen([sys.executable, "-c", code], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    assert process.stderr is not None
    for line in process.stderr:  # the first CMA-ES has begun: interrupted within its generations
        if "CMA-ES over" in line:
            break
    time.sleep(0.2)
    process.send_signal(signal.SIGINT)
    stdout, stderr = process.communicate(timeout=60)
    assert process.returncode == 130, stderr
    assert "keeping the best weights so far" in stderr and "Traceback" not in stderr
    recognizer = Recognizer.load(out)  # a whole, valid file
    assert recognizer.ensemble is not None and len(recognizer.ensemble.members) == 6


def test_a_ctrl_c_between_the_held_apart_tunes_keeps_the_tuned_weights(planted):
    """A Ctrl-C after the tune on every reference, outside a CMA-ES (CI saw one land in calibration, right after a
    CMA-ES that converged), ended `tune` with exit 130 and no file: the tuned weights were lost. Here a real SIGINT,
    through the CLI's own handler, arrives as the first held-apart tune begins: the tuned weights are kept, the
    same as an uninterrupted tune's, and the held-apart checks are left out."""
    import os

    from cookstate.runtime.base.signals import interrupt_on_termination
    from cookstate.runtime.stored.embeddingfile import Embeddings
    from cookstate.runtime.stored.rescore import candidates_from_files, text_side_of
    from cookstate.runtime.stored.tuning import load_references, tune

    runs = [str(run) for run in planted["runs"].values()]
    at = {str(run): ANNOTATED[name] for name, run in planted["runs"].items()}
    text = text_side_of([Embeddings.load(run) for run in runs])
    pairs = candidates_from_files([planted["candidates"]])
    references, region = load_references(runs, at, text, pairs, "entire")
    said: list[str] = []

    def ctrl_c_at_the_second_cma_es(line: str) -> None:
        said.append(line)
        if sum("CMA-ES over" in s for s in said) == 2:
            os.kill(os.getpid(), signal.SIGINT)

    with interrupt_on_termination():
        stopped = tune(references, text, pairs, region, 0, 30, 10, ctrl_c_at_the_second_cma_es)
    whole = tune(references, text, pairs, region, 0, 30, 10, lambda line: None)
    assert stopped.interrupted and not whole.interrupted
    assert "interrupted while recordings were held apart: keeping the best weights so far" in said[-1], said
    assert stopped.recognizer.ensemble == whole.recognizer.ensemble and stopped.loss == whole.loss
    assert stopped.recognizer.threshold == whole.recognizer.threshold
    assert not any("held_apart_diff" in row for row in stopped.rows)
    assert all("held_apart_diff" in row for row in whole.rows)
