"""The commands over a corpus of recordings: encode (each into a stored run, in worker processes or on a
Ray cluster) and evaluate (the paper's result table from an evaluation plan)."""

from __future__ import annotations

import sys
from pathlib import Path

from cookstate.runtime.base.errors import CookstateError
from cookstate.runtime.frames.ticks import DEFAULT_RATE_HZ

from .common import COUNT, RATE, add_model_args, number_type, parse_regions, print_json, window_arg


def _check_parallel(args) -> None:
    """--ray needs Ray: said before any work (exit 2), naming the extra to install."""
    if args.ray:
        from cookstate.runtime.stored.raycluster import import_ray

        import_ray()


def _encode_plan(args):
    """encode's recordings and settings: from --plan (its folders as evaluate names them), or SOURCES and
    the flags of `run`."""
    from cookstate.runtime.stored.corpus import pairs_in, recordings_in
    from cookstate.runtime.stored.encodejob import EncodeSettings
    from cookstate.runtime.stored.experiment import EvaluationPlan, encode_settings, plan_recordings

    precision = "int8" if args.int8 else "fp32"
    if args.plan is not None:
        given = [flag for flag, value in (("SOURCES", args.sources), ("--region", args.region),
                 ("--prompt", args.prompt), ("--positive", args.positive), ("--rate", args.rate),
                 ("--topic", args.topic)) if value]  # fmt: skip
        if given:
            raise CookstateError(f"--plan {args.plan} names the recordings, regions, prompts, rate and topics; "
                                 f"drop {', '.join(given)}")  # fmt: skip
        plan = EvaluationPlan.load(args.plan)
        plan.check_recordings()
        model_dir = args.model or plan.model_dir
        if model_dir is None:
            raise CookstateError(f"{args.plan} names no model; pass --model MODEL_DIR")
        settings = encode_settings(plan, model_dir, precision, args.threads, args.require_int8)
        return plan_recordings(plan, args.out), settings
    if not args.sources:
        raise CookstateError("encode needs SOURCES (videos, bags, folders of them, globs) or --plan PLAN.toml")
    if args.model is None:
        raise CookstateError("encode needs --model MODEL_DIR")
    from cookstate.runtime.towers.prompts import PromptPair

    positives, negatives = args.positive or [], args.negative or []
    if len(positives) != len(negatives):
        raise CookstateError("give --positive and --negative in pairs (one --negative per --positive)")
    prompts = [*(args.prompt or []), *(PromptPair.adhoc(p, n) for p, n in zip(positives, negatives))]
    if not prompts:
        raise CookstateError("encode needs --prompt CHANGE:STYLE (or --positive/--negative)")
    settings = EncodeSettings(
        str(args.model), precision, args.threads, tuple(parse_regions(args.region)), tuple(prompts),
        args.rate or DEFAULT_RATE_HZ, args.window, args.require_int8,
    )  # fmt: skip
    return pairs_in(args.out, recordings_in(args.sources, args.topic)), settings


def cmd_encode(args) -> int:
    from cookstate.runtime.stored.corpus import CorpusInterrupted, corpus_record, encode_corpus

    _check_parallel(args)
    pairs, settings = _encode_plan(args)
    if not settings.regions:
        raise CookstateError("encode needs --region NAME=x,y,w,h: one box for every recording of the corpus")
    try:
        summary = encode_corpus(
            pairs,
            settings,
            workers=args.workers,
            ray=args.ray,
            retries=args.retries,
            progress=sys.stderr.isatty(),
            log=lambda m: print(m, file=sys.stderr),
            record=corpus_record(args.out),
        )
    except CorpusInterrupted as stop:  # what was stored before the stop, and what was not
        print(stop.summary.table(), flush=True)
        print(f"cookstate: interrupted; {corpus_record(args.out)} lists how far each recording got", file=sys.stderr)
        return 130
    print(summary.table())
    return 1 if summary.failed else 0


def _parallel_args(p) -> None:
    p.add_argument(
        "--workers",
        type=COUNT,
        metavar="N",
        help="encode in N processes, each loading the model once (default 1: in this process); with --ray, "
        "N actors (default: the cluster's CPUs over the threads per actor)",
    )
    p.add_argument(
        "--ray", metavar="HOST:PORT|auto|local", help='encode on a Ray cluster (pip install "cookstate[cluster]")'
    )


def add_encode(sub) -> None:
    p = sub.add_parser(
        "encode", help="encode many recordings into stored runs CORPUS/NAME, in parallel or on a Ray cluster"
    )
    p.add_argument("sources", nargs="*", metavar="SOURCE", help="videos, bags, folders of them, glob patterns")
    p.add_argument("--plan", metavar="PLAN_TOML", help="all of an evaluation plan's recordings, with its settings")
    p.add_argument("--model", metavar="MODEL_DIR")
    p.add_argument("--region", action="append", metavar="NAME=x,y,w,h")
    p.add_argument("--rate", type=RATE, help="samples per second (default 10)")
    p.add_argument("--topic", metavar="NAME", help="image topic of the bags (default: each bag's only image topic)")
    window_arg(p)
    p.add_argument("--out", required=True, metavar="CORPUS_DIR")
    p.add_argument("--retries", type=number_type("a whole number ≥ 0", integer=True, minimum=0), default=2,
                   help="times a recording whose worker died is encoded again (default 2)")  # fmt: skip
    _parallel_args(p)
    add_model_args(p)
    p.set_defaults(func=cmd_encode, writes=("out", "folder"))


def cmd_evaluate(args) -> int:
    from cookstate.runtime.stored.experiment import (
        EvaluationPlan,
        evaluate,
        format_recording_table,
        format_results_table,
        write_results_csv,
    )
    from cookstate.runtime.stored.outfolder import claim_output

    _check_parallel(args)
    plan = EvaluationPlan.load(args.plan)
    args.model_dir = args.model or plan.model_dir
    if args.model_dir is None:
        raise CookstateError(f"{args.plan} names no model; pass --model MODEL_DIR")
    recognizers = _plan_recognizers(args.recognizer or [], plan)
    with claim_output(args.out, overwrite=True):  # one evaluate per --out; it reuses its own valid series
        rows = evaluate(
            plan,
            args.model_dir,
            args.out,
            precision="int8" if args.int8 else "fp32",
            threads=args.threads,
            require_int8=args.require_int8,
            progress=sys.stderr.isatty(),
            log=lambda m: print(m, file=sys.stderr),
            workers=args.workers,
            ray=args.ray,
        )
        if recognizers:
            from cookstate.runtime.stored.weightedruns import evaluate_recognizers
            from cookstate.runtime.towers.scoring import TextSide

            rows += evaluate_recognizers(plan, args.out, recognizers, TextSide.open(args.model_dir, args.threads))
        csv_path = write_results_csv(rows, Path(args.out) / "results.csv")
    if args.json:
        print_json(rows)
    else:
        if not rows or not rows[0]["semantic"]:
            print("# random weights: these Diff values prove the machinery, not recognition")
        print(format_results_table(rows, [v.name for v in plan.unknown]))
        print()
        print(format_recording_table(rows))
        print(f"wrote {csv_path}", file=sys.stderr)
    return 0


def _plan_recognizers(paths: list[str], plan) -> list:
    """evaluate --recognizer's files, each on a region the plan encodes (checked before any recording is)."""
    from cookstate.runtime.method.recognizer import Recognizer

    recognizers = [Recognizer.load(path) for path in paths]
    regions = [region.name for region in plan.regions]
    for path, recognizer in zip(paths, recognizers):
        if recognizer.region not in regions:
            raise CookstateError(
                f"--recognizer {path} watches region {recognizer.region!r}, which {plan.path} does not encode "
                f"(its regions: {', '.join(regions)})"
            )
    return recognizers


def add_evaluate(sub) -> None:
    p = sub.add_parser("evaluate", help="the paper's result table from an evaluation file")
    p.add_argument("plan", metavar="PLAN_TOML")
    p.add_argument("--model", metavar="MODEL_DIR")
    p.add_argument("--out", required=True, metavar="DIR", help="series of every video go here (reused when valid)")
    p.add_argument("--json", action="store_true")
    p.add_argument("--recognizer", action="append", metavar="FILE",
                   help="one more condition: this recognizer's pair or ensemble (weights kept), calibrated on the "
                   "plan's reference like the others; repeatable")  # fmt: skip
    _parallel_args(p)
    add_model_args(p, prompts=False)
    p.set_defaults(func=cmd_evaluate, writes=("out", "folder"))
