"""The commands over one recording: run (score a video into a stored run), calibrate (a threshold from a
stored run), detect (a recognizer on a video, a bag, a live source or a stored run)."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from cookstate.runtime.base.errors import CookstateError
from cookstate.runtime.base.files import check_writable_output

from .common import (
    FINITE,
    NON_NEGATIVE,
    RATE,
    SECONDS,
    add_model_args,
    given_prompts,
    load_model,
    open_given_source,
    parse_regions,
    print_json,
    read_table,
    refuse_unused,
    video_args,
    video_flags,
    window_arg,
)


def _print_event(event) -> None:
    from cookstate.runtime.towers.prompts import shown_prompt

    print(
        f"event: {shown_prompt(event.prompt, event.positive)} in {event.region} changed at t={event.t:.2f} s "
        f"(value {event.value:.4f} >= threshold {event.threshold:.4f})",
        flush=True,
    )


def cmd_run(args) -> int:
    from cookstate.runtime.method.recognizer import Recognizer
    from cookstate.runtime.stored.recording import record_series

    if args.overlay is not None:
        check_writable_output(args.overlay, "--overlay", folder=False)
    recognizers = [Recognizer.load(r) for r in args.recognizer or []]
    args.rate = _rate_for(recognizers, args.rate)
    model = load_model(args)
    prompts = given_prompts(args, model)
    if not prompts and not recognizers:
        raise CookstateError("run needs --prompt CHANGE:STYLE (or --positive/--negative, or --recognizer)")
    regions = parse_regions(args.region)
    with open_given_source(args) as source:
        result = record_series(
            model,
            source,
            regions,
            prompts,
            args.out,
            window=args.window,
            recognizers=recognizers,
            on_event=_print_event,
            timeout_s=args.timeout,
            progress=not args.live and sys.stderr.isatty(),
            overwrite=args.overwrite,
            overlay=args.overlay,
            store_embeddings=args.embeddings,
        )
    print(f"wrote {result.series_path}: {result.samples} frames ({result.status})", file=sys.stderr)
    if result.error:
        print(f"cookstate: error: {result.error}", file=sys.stderr)
        return 1
    return 130 if result.status == "interrupted" else 0


def add_run(sub) -> None:
    p = sub.add_parser("run", help="score a video into DIR/series.csv")
    p.add_argument("model_dir")
    p.add_argument("video")
    window_arg(p)
    p.add_argument("--recognizer", action="append", metavar="FILE", help="also watch for this change")
    p.add_argument(
        "--overlay", metavar="VIDEO", help="also write the sampled frames with boxes, scores and events drawn on them"
    )
    p.add_argument(
        "--embeddings",
        action=argparse.BooleanOptionalAction,
        default=True,
        help="keep every sample's image embeddings in DIR/embeddings.f32, for `cookstate rescore` and "
        "`select --prompts` (default on; ~4 KB per sample for two 512-d regions)",
    )
    video_args(p, True, recognizers=True)
    add_model_args(p)
    p.set_defaults(func=cmd_run, writes=("out", "folder"))


def _rate_for(recognizers, given: float | None) -> float:
    """--rate, or the rate the recognisers were calibrated at; a warning for each calibrated at another."""
    from cookstate.runtime.method.recognizer import recognizers_rate

    rate, warnings = recognizers_rate(recognizers, given)
    for warning in warnings:
        print(f"cookstate: WARNING: {warning}", file=sys.stderr)
    return rate


def _full_window_arg(p, default: bool | None) -> None:
    p.add_argument(
        "--full-window",
        action=argparse.BooleanOptionalAction,
        default=default,
        help="a detection needs a full window of samples (the default; a recognizer file's full_window); "
        "--no-full-window lets the mean of the first few samples fire, as cookstate 0.1 did",
    )


def cmd_calibrate(args) -> int:
    from cookstate.runtime.stored.experiment import calibrate_table

    table = read_table(args.series)
    recognizer, warnings = calibrate_table(
        table, args.at, args.region, args.prompt, args.window, args.discrete, args.ignore_first, args.full_window
    )
    for warning in warnings:
        print(f"cookstate: WARNING: {warning}", file=sys.stderr)
    recognizer.save(args.out)
    print(
        f"wrote {args.out}: {recognizer.prompt} on {recognizer.region}, threshold {recognizer.threshold:.6f}",
        file=sys.stderr,
    )
    return 0


def add_calibrate(sub) -> None:
    p = sub.add_parser("calibrate", help="threshold = SMA at the annotated time -> recognizer.json")
    p.add_argument("series", metavar="RUN_DIR|SERIES_CSV", help="a stored run's folder, or its series.csv")
    p.add_argument("--at", type=FINITE, required=True, metavar="SECONDS", help="annotated change time")
    p.add_argument("--region", required=True)
    p.add_argument("--prompt", help="default: the best by LA slope for that region")
    window_arg(p)
    p.add_argument("--discrete", action="store_true", help="snapshot data: no SMA")
    p.add_argument(
        "--ignore-first",
        type=NON_NEGATIVE,
        default=0.0,
        metavar="SECONDS",
        help="no detection before this time, stored in the recognizer (default 0)",
    )
    _full_window_arg(p, default=True)
    p.add_argument("--out", required=True)
    p.set_defaults(func=cmd_calibrate, writes=("out", "file"))


def cmd_detect(args) -> int:
    from cookstate.runtime.frames.bags import is_bag
    from cookstate.runtime.method.recognizer import Recognizer, series_rate_warning
    from cookstate.runtime.stored.recording import detect_in_video

    recognizer = Recognizer.load(args.recognizer)
    if args.positive or args.negative:
        if not (args.positive and args.negative):
            raise CookstateError("give --positive and --negative together")
        print(
            f"cookstate: note: scoring your sentences with the threshold calibrated for {recognizer.prompt}",
            file=sys.stderr,
        )
        recognizer = Recognizer(**{**recognizer.to_json(), "positive": args.positive, "negative": args.negative})
    if args.ignore_first is not None:
        recognizer.ignore_first = args.ignore_first
    if args.full_window is not None:
        recognizer.full_window = args.full_window
    if args.region:
        (region,) = parse_regions([args.region])
        recognizer.region, recognizer.box = region.name, region.box
    source_path = Path(str(args.input))
    source_is_series = (
        not args.live and not is_bag(source_path) and (source_path.suffix.lower() == ".csv" or source_path.is_dir())
    )
    if source_is_series:
        from cookstate.runtime.base.limits import DEFAULT_THREADS
        from cookstate.runtime.stored.rescore import recognizer_series

        refuse_unused(
            [
                *video_flags(args),
                ("--model", args.model),
                ("--rate", args.rate),
                ("--threads", args.threads != DEFAULT_THREADS),
            ],  # fmt: skip
            "detect on a video, a bag or a live source, which it encodes",
            f"{source_path} is a stored run or series, scored already",
        )
        table, series = recognizer_series(recognizer, source_path)  # the run's model scores what it lacks
        recognizer.check_model(table.meta.get("model"), f"the model that scored {table.path}")
        warning = series_rate_warning(recognizer, table)
        if warning is not None:
            print(f"cookstate: WARNING: {warning}", file=sys.stderr)
        detected, status, semantic = recognizer.detect(series.t, series.p_pos), "complete", table.meta.get("semantic")
    else:
        args.model_dir = args.model or recognizer.model_dir
        if args.model_dir is None:
            raise CookstateError("detect on a video needs --model MODEL_DIR (the recognizer names none)")
        if args.model is None and not Path(args.model_dir).is_dir():  # e.g. a recognizer copied elsewhere
            raise CookstateError(
                f"{args.recognizer} was calibrated with the model folder {args.model_dir}, which does not exist "
                "here; pass --model MODEL_DIR (it overrides the recognizer's)"
            )
        args.video, args.rate = args.input, _rate_for([recognizer], args.rate)
        model = load_model(args)
        with open_given_source(args) as source:
            result = detect_in_video(
                model,
                recognizer,
                source,
                args.out,
                args.timeout,
                on_event=None if args.json else _print_event,
                overwrite=args.overwrite,
            )
        if result.error:
            print(f"cookstate: error: {result.error}", file=sys.stderr)
        # the recorded event, not recognizer.detected_at: a signal may have kept its frame from the files
        detected = result.events[0].t if result.events else None
        status, semantic = result.status, model.semantic
    if args.json:
        # semantic: true, false, or null where nothing says (a series made by hand, with no run.json beside it)
        print_json({"detected": detected is not None, "t": detected, "semantic": semantic})
    if semantic is not True and source_is_series:  # a model loaded for a video has warned already
        said = "random weights" if semantic is False else "which weights scored it is unknown (no run.json beside it)"
        print(f"cookstate: note: {said}: not a recognition result", file=sys.stderr)
    if not args.json and detected is None:
        print(f"not detected ({status})")
    elif not args.json and status != "stopped":  # on video the event line has been printed already
        print(f"detected at t={detected:.2f} s")
    if detected is not None:
        return 0
    return {"timeout": 3, "interrupted": 130}.get(status, 1)


def add_detect(sub) -> None:
    p = sub.add_parser("detect", help="first time the SMA reaches the threshold")
    p.add_argument("recognizer")
    p.add_argument("input", metavar="VIDEO|BAG|RUN_DIR|SERIES_CSV")
    p.add_argument("--model", metavar="MODEL_DIR", help="default: the folder the recognizer was calibrated with")
    p.add_argument("--json", action="store_true")
    p.add_argument("--ignore-first", type=NON_NEGATIVE, metavar="SECONDS")
    _full_window_arg(p, default=None)
    p.add_argument("--region", metavar="NAME=x,y,w,h", help="where the recognizer's region is in this video")
    p.add_argument("--rate", type=RATE, help="samples per second (default: the rate it was calibrated at, or 10)")
    p.add_argument("--live", action="store_true")
    p.add_argument("--topic", metavar="NAME", help="image topic of a bag (default: its only image topic)")
    p.add_argument("--out", metavar="DIR", help="keep the series scored on the way")
    p.add_argument("--overwrite", action="store_true", help="replace the run --out holds already")
    p.add_argument("--timeout", type=SECONDS, metavar="SECONDS")
    p.add_argument("--positive", metavar="TEXT", help="score these sentences instead of the recognizer's prompt")
    p.add_argument("--negative", metavar="TEXT")
    add_model_args(p, prompts=False)
    p.set_defaults(func=cmd_detect, writes=("out", "folder"))
