"""`cookstate tune`: a weighted prompt ensemble tuned on stored runs (runtime/stored/tuning.py), written as a
recogniser file that detect, run --recognizer and the ROS node run as it was tuned."""

from __future__ import annotations

import sys

from cookstate.runtime.base.errors import CookstateError
from cookstate.runtime.base.limits import DEFAULT_THREADS, DEFAULT_TUNE_GENERATIONS

from .common import THREADS, number_type, window_arg
from .prompt_commands import _say_text_tower


def _annotated(values: list[str]) -> dict[str, float]:
    at: dict[str, float] = {}
    for value in values:
        run, sep, seconds = value.rpartition("=")
        try:
            at[run] = float(seconds)
        except ValueError:
            sep = ""
        if not sep or not run or not 0 <= at.get(run, -1) < float("inf"):
            raise CookstateError(f"--at {value!r}: give RUN_DIR=SECONDS (a time in seconds, >= 0)")
    return at


def cmd_tune(args) -> int:
    from cookstate.runtime.base.signals import interrupt_on_termination
    from cookstate.runtime.stored.embeddingfile import Embeddings
    from cookstate.runtime.stored.rescore import candidates_from_files, text_side_of
    from cookstate.runtime.stored.tuning import load_references, tune

    at = _annotated(args.at)
    runs = [Embeddings.load(run) for run in args.runs]
    text = text_side_of(runs, args.model, threads=args.threads)
    pairs = candidates_from_files(args.prompts)
    text.prompt_matrix(pairs)  # every sentence embedded now, through the sentence cache, once
    _say_text_tower(text)  # as select says it: how many sentences the text tower embedded, how many were cached
    references, region = load_references(args.runs, at, text, pairs, args.region)
    log = lambda line: print(line, file=sys.stderr)  # noqa: E731
    with interrupt_on_termination():
        result = tune(references, text, pairs, region, args.seed, args.generations, args.window, log)
    for warning in result.warnings:
        print(f"cookstate: WARNING: {warning}", file=sys.stderr)
    result.recognizer.save(args.out)
    print(f"{'recording':<28} {'annotated':>9} {'J':>8} {'held-apart Diff':>15} {'best pair Diff':>14}  best pair")
    for row in result.rows:
        diff = row.get("held_apart_diff", "-")
        pair = row.get("best_pair_diff", "-")
        show = lambda v: "NA" if v is None else (f"{v:.1f}" if isinstance(v, float) else v)  # noqa: E731
        print(f"{row['recording']:<28} {row['annotated']:>9.1f} {row['objective']:>8.4f} {show(diff):>15} "
              f"{show(pair):>14}  {row.get('best_pair', '-')}")  # fmt: skip
    if len(result.rows) < 2:
        print("cookstate: note: one reference: no recording held apart, so no detection error was measured",
              file=sys.stderr)  # fmt: skip
    if not text.semantic:
        print("cookstate: note: random weights: these weights and errors prove the machinery, not recognition",
              file=sys.stderr)  # fmt: skip
    weights = ", ".join(f"{m.prompt} {m.w_positive:.3f}/{m.w_negative:.3f}" for m in result.recognizer.ensemble.members)
    print(f"wrote {args.out}: ensemble of {len(pairs)} pairs on {region}, J={result.loss:.4f}; weights "
          f"(positive/negative): {weights}", file=sys.stderr)  # fmt: skip
    return 130 if result.interrupted else 0


def add_tune(sub) -> None:
    p = sub.add_parser("tune", help="weights of a prompt ensemble tuned on stored runs (CMA-ES) -> recognizer.json")
    p.add_argument("runs", nargs="+", metavar="RUN_DIR", help="stored runs (references), each with --at")
    p.add_argument("--prompts", action="append", required=True, metavar="FILE",
                   help="candidate pairs (TOML, as select --prompts); repeatable")  # fmt: skip
    p.add_argument("--at", action="append", required=True, metavar="RUN_DIR=SECONDS",
                   help="a reference's annotated time; one per RUN_DIR")  # fmt: skip
    p.add_argument("--region", help="region to tune on (default: the first run's first)")
    p.add_argument(
        "--seed",
        type=number_type("a whole number >= 0", integer=True, minimum=0),
        default=0,
        help="CMA-ES seed: one seed, one file (default 0)",
    )
    generations = number_type("a whole number >= 1", integer=True, minimum=1)
    p.add_argument("--generations", type=generations, default=DEFAULT_TUNE_GENERATIONS,
                   help=f"most CMA-ES generations (default {DEFAULT_TUNE_GENERATIONS})")  # fmt: skip
    window_arg(p, "SMA window of the recogniser")
    p.add_argument("--model", metavar="MODEL_DIR", help="model folder (default: the first run's)")
    p.add_argument("--threads", type=THREADS, default=DEFAULT_THREADS, help="text tower threads (default auto)")
    p.add_argument("--out", required=True, metavar="FILE", help="the ensemble recogniser (.json)")
    p.set_defaults(func=cmd_tune, writes=("out", "file"))
