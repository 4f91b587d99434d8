"""`cookstate` command line: each command is a few lines over a function a robot program can call."""

from __future__ import annotations

import argparse
import math
import re
import sys
from pathlib import Path

# Only light modules here: main() installs the SIGTERM/SIGHUP handlers, so the heavy ones (numpy, OpenCV,
# onnxruntime: ~0.2 s) are imported after it, where a signal already ends the command quietly.
from cookstate.cli.ros2 import add_ros2_parser, node_inputs, split_ros2_arguments
from cookstate.runtime.base.errors import CookstateError
from cookstate.runtime.base.files import check_writable_output
from cookstate.runtime.base.limits import MAX_RATE_HZ, MAX_SECONDS, MAX_THREADS, MAX_WINDOW
from cookstate.runtime.base.signals import interrupt_on_termination
from cookstate.runtime.frames.ticks import DEFAULT_RATE_HZ


def _number_type(
    rule: str, integer: bool = False, minimum: float | None = None, positive: bool = False, maximum: float | None = None
):
    """An argparse type: a finite number (whole where `integer`) within bounds. argparse names the flag in
    its error and exits 2, before any work."""

    def parse(text: str):
        try:
            value = int(text) if integer else float(text)
        except ValueError:
            value = None
        if (
            value is None
            or not math.isfinite(value)
            or (minimum is not None and value < minimum)
            or (positive and value <= 0)
            or (maximum is not None and value > maximum)
        ):
            raise argparse.ArgumentTypeError(f"must be {rule}, got {text!r}")
        return value

    return parse


# the ranges are limits.py's, shared with recogniser files, plans and the Python API
FINITE = _number_type("a finite number")
SECONDS = _number_type(f"a number of seconds > 0 and ≤ {MAX_SECONDS:g}", positive=True, maximum=MAX_SECONDS)
NON_NEGATIVE = _number_type(f"a number of seconds ≥ 0 and ≤ {MAX_SECONDS:g}", minimum=0, maximum=MAX_SECONDS)
RATE = _number_type(f"a number of Hz > 0 and ≤ {MAX_RATE_HZ:g}", positive=True, maximum=MAX_RATE_HZ)
WINDOW = _number_type(f"a whole number from 1 to {MAX_WINDOW}", integer=True, minimum=1, maximum=MAX_WINDOW)
COUNT = _number_type("a whole number ≥ 1", integer=True, minimum=1)
_THREAD_COUNT = _number_type(
    f"a whole number from 1 to {MAX_THREADS} or 'auto'", integer=True, minimum=1, maximum=MAX_THREADS
)


def THREADS(text: str):  # noqa: N802 (an argparse type, named like the others)
    """--threads: a whole number ≥ 1, or "auto" (measured at start-up, see session.EncoderSession)."""
    from cookstate.runtime.base.limits import AUTO

    return AUTO if text == AUTO else _THREAD_COUNT(text)


def _regions(texts) -> list:
    """`--region NAME=x,y,w,h` arguments as Regions."""
    from cookstate.runtime.towers.preprocess import Region

    return [Region.parse(text) for text in texts or []]


def _model(args):
    from cookstate.runtime.towers.framepath import Model

    return Model(
        args.model_dir, precision="int8" if args.int8 else "fp32", threads=args.threads, require_int8=args.require_int8
    )


def _prompts(args, model) -> list:
    prompts = list(args.prompt or [])
    positives, negatives = args.positive or [], args.negative or []
    if len(positives) != len(negatives):
        raise CookstateError("give --positive and --negative in pairs (one --negative per --positive)")
    prompts += [model.adhoc_pair(p, n) for p, n in zip(positives, negatives)]
    return prompts


def _add_model_args(p, prompts: bool = True, image_encoder: bool = True) -> None:
    """The model's flags; `image_encoder=False` (rescore: no frame is encoded or decoded) leaves out --int8
    and --max-pixels, and --threads is the text tower's."""
    from cookstate.runtime.base.limits import DEFAULT_THREADS

    if image_encoder:
        p.add_argument(
            "--int8",
            action="store_true",
            help="use the int8 image encoder (export with --quantize int8); it is checked on this CPU first, and "
            "the fp32 graph runs, with a warning, where int8 is not accurate here",
        )
        p.add_argument(
            "--require-int8",
            action="store_true",
            help="with --int8: refuse to run, rather than fall back to fp32, where int8 is not accurate on this CPU",
        )
    p.add_argument(
        "--threads",
        type=THREADS,
        default=DEFAULT_THREADS,
        help="onnxruntime threads: a whole number, or auto (default: measures 1 and 2 at start-up; on a live "
        "source or the node, the fewest that keep the pace, judged on the real samples and re-tried beside the stream)"
        if image_encoder
        else "onnxruntime threads of the text tower, for sentences given directly (default auto)",
    )
    if image_encoder:
        p.add_argument(
            "--max-pixels",
            type=COUNT,
            metavar="N",
            help="refuse encoded images (stills, compressed bag frames, stream packets) declaring more pixels "
            "than this, before decoding them (default 50000000)",
        )
    if prompts:
        p.add_argument(
            "--prompt", action="append", metavar="CHANGE:STYLE", help="prompt set entry, e.g. vaporization:b"
        )
        p.add_argument("--positive", action="append", metavar="TEXT", help="ad-hoc positive sentence")
        p.add_argument("--negative", action="append", metavar="TEXT", help="ad-hoc negative sentence")


def _print_json(obj) -> None:
    from cookstate.runtime.base.files import json_text

    print(json_text(obj, "the output"), flush=True)


# -- commands -------------------------------------------------------------------------------------
def cmd_export(args) -> int:
    try:
        from cookstate.export.exporter import export_model
    except ImportError as exc:
        raise CookstateError(f"export needs the exporter's extras ({exc}): pip install 'cookstate[export]'") from None
    pretrained = None if args.pretrained in (None, "none") else args.pretrained
    if args.pretrained is None and args.checkpoint is None:
        pretrained = "openai"
    export_model(
        args.model,
        args.out,
        pretrained=pretrained,
        checkpoint=args.checkpoint,
        pretrained_config=args.pretrained_config,
        prompts_file=args.prompts,
        quantize=args.quantize,
        text_encoder=args.text_encoder,
        overwrite=args.overwrite,
        model_config=args.model_config,
        check_images=args.check_image or (),
        log=lambda m: print(m, file=sys.stderr),
        seed=args.seed,
    )
    return 0


def cmd_score(args) -> int:
    from cookstate.runtime.stored.recording import score_images

    model = _model(args)
    prompts = _prompts(args, model)
    regions = _regions(args.region) or None
    failures = 0
    for path, scores, error in score_images(model, args.images, regions, prompts):
        if error is not None:
            failures += 1
            print(f"cookstate: error: {error}", file=sys.stderr)
            continue
        for record in scores.records():
            record = {"image": str(path), **record, "semantic": model.semantic, "encoder": model.encoder.precision}
            if args.json:
                _print_json(record)
            else:
                print(
                    f"{record['image']}  {record['region']:<10} {record['prompt']:<18} p_pos={record['p_pos']:.4f}  "
                    f"cos_pos={record['cos_pos']:+.4f} cos_neg={record['cos_neg']:+.4f}"
                )
    return 1 if failures else 0


def cmd_embed(args) -> int:
    from cookstate.runtime.towers.addprompts import embed_prompt_file

    for change in embed_prompt_file(args.model_dir, args.prompts, threads=args.threads):
        print(f"embedded {change} into {args.model_dir}", file=sys.stderr)
    return 0


def _source(args):
    from cookstate.runtime.frames.sources import open_source

    # a camera or stream that does not open within --timeout is a timeout (exit 3), not a 30 s hang
    timeout = getattr(args, "timeout", None)
    return open_source(args.video, rate_hz=args.rate, live=args.live, topic=args.topic, open_timeout_s=timeout)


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
    model = _model(args)
    prompts = _prompts(args, model)
    if not prompts and not recognizers:
        raise CookstateError("run needs --prompt CHANGE:STYLE (or --positive/--negative, or --recognizer)")
    regions = _regions(args.region)
    with _source(args) as source:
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


RATE_OF_RECOGNIZERS = "samples per second (default: the rate its recognizers were calibrated at, or 10)"


def _rate_for(recognizers, given: float | None) -> float:
    """--rate, or the rate the recognisers were calibrated at; a warning for each calibrated at another."""
    from cookstate.runtime.method.recognizer import recognizers_rate

    rate, warnings = recognizers_rate(recognizers, given)
    for warning in warnings:
        print(f"cookstate: WARNING: {warning}", file=sys.stderr)
    return rate


def _table(path):
    from cookstate.runtime.stored.seriescsv import read_series

    return read_series(path)


def _candidate_prompts(args, text) -> list:
    """--prompt names, every pair of --prompts files, and --positive/--negative pairs, in that order."""
    from cookstate.runtime.stored.rescore import candidates_from_files
    from cookstate.runtime.towers.prompts import unique_prompts

    prompts = [*(args.prompt or []), *candidates_from_files(args.prompts or [])]
    positives, negatives = args.positive or [], args.negative or []
    if len(positives) != len(negatives):
        raise CookstateError("give --positive and --negative in pairs (one --negative per --positive)")
    return unique_prompts(prompts + [text.adhoc_pair(p, n) for p, n in zip(positives, negatives)])


def _text_side(args, runs):
    """The text side of the model that encoded the stored runs (--model, else the first run's model_dir)."""
    from cookstate.runtime.stored.rescore import text_side_of

    return text_side_of(runs, args.model, threads=args.threads)


def _say_text_tower(text) -> None:
    if text.sentences_embedded:
        tower = text.text_encoder
        print(
            f"cookstate: embedded {text.sentences_embedded} new sentences with the {tower.precision} text tower in "
            f"{text.text_tower_s:.2f} s ({1000 * text.text_tower_s / text.sentences_embedded:.0f} ms per sentence, "
            "its loading included); "
            + (f"kept in the sentence cache {text.cache.path}" if text.cache.usable else "the sentence cache is off"),
            file=sys.stderr,
        )
    if text.sentences_from_cache:
        print(
            f"cookstate: {text.sentences_from_cache} sentences from the sentence cache {text.cache.path}",
            file=sys.stderr,
        )


def _slope(value: float) -> str:
    """Four significant digits at any scale: a slope of -1.46e-7 is not `-0.000000`."""
    return f"{value:+.3e}"


def _reference_labels(references: list[str]) -> dict[str, str]:
    """Each reference as the table shows it: its folder's name, or the whole path where names repeat."""
    names = [Path(r).name or r for r in references]
    return {r: (n if names.count(n) == 1 else r) for r, n in zip(references, names)}


def _print_ranking(rows: list[dict], semantic, references: list[str], sentences: dict[str, str], hidden: int) -> None:
    """`sentences`: each prompt's positive sentence, shown for sentences given directly (not adhoc:<hash>)."""
    from cookstate.runtime.towers.prompts import shown_prompt

    if semantic is False:
        print("# random weights: slopes prove the machinery, not which prompt recognises the change")
    shown = {r["prompt"]: shown_prompt(r["prompt"], sentences.get(r["prompt"])) for r in rows}
    if any(r.get("text") == "int8 screen" for r in rows):
        print("# --text-int8: rows marked [int8 screen] were ranked by the int8 text tower only; the others by fp32")
    mark = {id(r): "  [int8 screen]" if r.get("text") == "int8 screen" else "" for r in rows}
    width = max([22, *(len(s) for s in shown.values())])
    if len(references) > 1:
        labels = _reference_labels(references)
        print(f"# {len(references)} references: ranked by the worst slope across them (per second); the mean beside it")
        print(f"{'region':<12} {'prompt':<{width}} {'worst slope':>11} {'mean slope':>11}  worst on")
        for r in rows:
            best = "  <- best" if r["best"] else ""
            print(
                f"{r['region']:<12} {shown[r['prompt']]:<{width}} {_slope(r['slope']):>11} "
                f"{_slope(r['mean_slope']):>11}  {labels[r['worst']]}{best}{mark[id(r)]}"
            )
    else:
        print(f"{'region':<12} {'prompt':<{width}} {'LA slope /s':>11}")
        for r in rows:
            best = "  <- best" if r["best"] else ""
            print(f"{r['region']:<12} {shown[r['prompt']]:<{width}} {_slope(r['slope']):>11}{best}{mark[id(r)]}")
    if hidden:
        print(f"# {hidden} more rows not shown (--top)")


def _video_flags(args) -> list[tuple[str, object]]:
    """The flags of commands that encode a video, with what was given: none of them applies to a stored run."""
    return [
        ("--int8", args.int8),
        ("--require-int8", args.require_int8),
        ("--max-pixels", args.max_pixels),
        ("--live", args.live),
        ("--topic", args.topic),
        ("--out", args.out),
        ("--timeout", args.timeout),
        ("--overwrite", args.overwrite),
    ]


def _refuse_unused(flags: list[tuple[str, object]], applies_to: str, source: str) -> None:
    """A flag given where it would do nothing is refused, naming it, rather than silently dropped."""
    ignored = [flag for flag, given in flags if given]
    if ignored:
        raise CookstateError(
            f"{', '.join(ignored)} appl{'ies' if len(ignored) == 1 else 'y'} to {applies_to}; {source}: "
            f"drop {', '.join(ignored)}"
        )


def cmd_select(args) -> int:
    inputs = [Path(str(i)) for i in args.inputs]
    if len(inputs) == 2 and (inputs[0] / "manifest.json").is_file():  # MODEL_DIR VIDEO: score first
        if args.out is None:
            raise CookstateError("select MODEL_DIR VIDEO needs --out DIR for the series it records")
        from cookstate.runtime.stored.recording import record_series

        if args.text_int8:
            raise CookstateError("--text-int8 screens candidates on stored runs; select MODEL_DIR VIDEO scores the "
                                 "video's prompts as they are: drop --text-int8")  # fmt: skip
        args.model_dir, args.video = inputs
        model = _model(args)
        prompts = _prompts(args, model) or model.prompt_names
        with _source(args) as source:
            result = record_series(
                model,
                source,
                _regions(args.region),
                prompts,
                args.out,
                progress=sys.stderr.isatty(),
                overwrite=args.overwrite,
            )
        if result.status == "interrupted":
            return 130
        if result.status != "complete":
            raise CookstateError(result.error or f"scoring stopped ({result.status}); nothing ranked")
        inputs = [Path(args.out)]
        args.prompts = args.prompt = args.positive = None  # scored just now: rank that series as it is
    else:  # stored runs or a series: no frame is encoded, so the image encoder's flags would be ignored
        _refuse_unused(
            [*_video_flags(args), ("--region", args.region), ("--rate", args.rate != DEFAULT_RATE_HZ)],
            "select MODEL_DIR VIDEO, which encodes a video",
            f"{inputs[0]} is a stored run or series",
        )
    candidates = bool(args.prompts or args.prompt or args.positive or len(inputs) > 1)
    if args.text_int8 and not candidates:
        raise CookstateError(
            "--text-int8 screens candidate sentences on stored runs (--prompts FILE, --positive/--negative, or "
            f"several runs); {inputs[0]} is ranked by the series it holds: drop --text-int8"
        )
    if candidates:  # candidates on stored embeddings
        from cookstate.runtime.stored.embeddingfile import Embeddings
        from cookstate.runtime.stored.rescore import rank_candidates

        runs = [Embeddings.load(path) for path in inputs]
        text = _text_side(args, runs)
        prompts = _candidate_prompts(args, text) or text.prompt_names
        if args.text_int8:
            from cookstate.runtime.stored.rescore import screen_then_rank
            from cookstate.runtime.towers.scoring import TextSide

            screen = TextSide.open(text.folder, threads=args.threads, text_precision="int8")
            rows = screen_then_rank(runs, text, screen, prompts, top=args.top or 10)
            _say_text_tower(screen)
            confirmed = len({r["prompt"] for r in rows if r["text"] == "fp32"})
            print(
                f"cookstate: --text-int8: {confirmed} of {len({r['prompt'] for r in rows})} candidates ranked again "
                "with the fp32 text tower (the rest could not reach the top rows)",
                file=sys.stderr,
            )
        else:
            rows = rank_candidates(runs, text, prompts)
        references = [str(run.folder) for run in runs]  # the keys of each row's `slopes`
        _say_text_tower(text)
        semantic = text.semantic
        sentences = {p.name: p.positive for p in prompts if not isinstance(p, str)}
    else:
        from cookstate.runtime.stored.experiment import (
            rank_prompts,  # OpenCV and Pillow with it: not for candidates on stored runs
        )

        table = _table(inputs[0])
        rows = rank_prompts(table)
        references = [str(inputs[0])]
        semantic = table.meta.get("semantic")
        sentences = {name: pair.get("positive") for name, pair in table.meta.get("prompts", {}).items()}
    hidden = max(0, len(rows) - args.top) if args.top else 0
    rows = rows[: args.top] if args.top else rows
    if args.json:
        # several references: `slopes` by reference (as given), `worst` the one that gave `slope`
        across = ("mean_slope", "slopes", "worst") if len(inputs) > 1 else ()  # one: its slope is the slope
        _print_json(
            [
                {key: r[key] for key in ("region", "prompt", "slope", *across, "text") if key in r}
                | {"semantic": semantic}
                for r in rows
            ]
        )
    else:
        _print_ranking(rows, semantic, references, sentences, hidden)
    return 0


def cmd_rescore(args) -> int:
    from cookstate.runtime.stored.embeddingfile import Embeddings
    from cookstate.runtime.stored.rescore import rescore

    run = Embeddings.load(args.run_dir)
    text = _text_side(args, [run])
    prompts = _candidate_prompts(args, text)
    if not prompts:
        raise CookstateError("rescore needs --prompt CHANGE:STYLE, --prompts FILE.toml or --positive/--negative")
    path = rescore(run, text, prompts, args.out, window=args.window, overwrite=args.overwrite)
    _say_text_tower(text)
    print(f"wrote {path}: {len(run.t)} samples x {len(run.regions)} regions x {len(prompts)} prompts", file=sys.stderr)
    return 0


def cmd_calibrate(args) -> int:
    from cookstate.runtime.stored.experiment import calibrate_table

    table = _table(args.series)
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


def cmd_detect(args) -> int:
    from cookstate.runtime.frames.bags import is_bag
    from cookstate.runtime.method.recognizer import Recognizer, rate_warning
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
        (region,) = _regions([args.region])
        recognizer.region, recognizer.box = region.name, region.box
    source_path = Path(str(args.input))
    source_is_series = (
        not args.live and not is_bag(source_path) and (source_path.suffix.lower() == ".csv" or source_path.is_dir())
    )
    if source_is_series:
        from cookstate.runtime.base.limits import DEFAULT_THREADS

        _refuse_unused(
            [
                *_video_flags(args),
                ("--model", args.model),
                ("--rate", args.rate),
                ("--threads", args.threads != DEFAULT_THREADS),
            ],  # fmt: skip
            "detect on a video, a bag or a live source, which it encodes",
            f"{source_path} is a stored run or series, scored already",
        )
        table = _table(source_path)
        recognizer.check_model(table.meta.get("model"), f"the model that scored {table.path}")
        if table.meta.get("rate_hz") is not None:  # a series made by hand says no rate
            warning = rate_warning(recognizer, float(table.meta["rate_hz"]), f"the series {table.path}")
            if warning is not None:
                print(f"cookstate: WARNING: {warning}", file=sys.stderr)
        series = table.get(recognizer.region, recognizer.prompt)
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
        model = _model(args)
        with _source(args) as source:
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
        _print_json({"detected": detected is not None, "t": detected, "semantic": semantic})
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
        str(args.model), precision, args.threads, tuple(_regions(args.region)), tuple(prompts),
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
        csv_path = write_results_csv(rows, Path(args.out) / "results.csv")
    if args.json:
        _print_json(rows)
    else:
        if not rows or not rows[0]["semantic"]:
            print("# random weights: these Diff values prove the machinery, not recognition")
        print(format_results_table(rows, [v.name for v in plan.unknown]))
        print()
        print(format_recording_table(rows))
        print(f"wrote {csv_path}", file=sys.stderr)
    return 0


def cmd_plot(args) -> int:
    try:
        from cookstate.plot import plot_series
    except ImportError as exc:
        raise CookstateError(f"plot needs matplotlib ({exc}): pip install 'cookstate[plot]'") from None

    plot_series(
        args.series,
        args.out,
        recognizer=args.recognizer,
        annotated=args.annotated,
        video=args.video,
        region=args.region,
        top=args.top,
        unit_range=args.unit_range,
    )
    print(f"wrote {args.out}", file=sys.stderr)
    return 0


def cmd_ros(args) -> int:
    from cookstate.runtime.robot.ros1 import CookstateNode, import_ros

    import_ros()  # without rospy: exit 2 naming the Debian packages, before the model loads
    node = CookstateNode(**node_inputs(args), ros_argv=args.ros_arguments)
    node.spin()
    return 0


def _split_ros_arguments(argv: list[str]) -> tuple[list[str], list[str]]:
    """`cookstate ros ... image:=/camera/rgb state:=/lab/state __name:=pot`: ROS remappings go to rospy."""
    if argv and argv[0] == "ros2":
        return split_ros2_arguments(argv)
    if not argv or argv[0] != "ros":
        return argv, []
    remapping = re.compile(r"^(__[a-z]+|[~/A-Za-z_][\w/~]*):=")
    return [a for a in argv if not remapping.match(a)], [a for a in argv if remapping.match(a)]


def cmd_lab(args) -> int:
    try:
        from cookstate.lab.server import serve
    except ModuleNotFoundError as exc:
        if (exc.name or "").split(".")[0] not in ("starlette", "uvicorn"):
            raise
        raise CookstateError(
            f"the lab is a web page served with Starlette and uvicorn ({exc}): pip install 'cookstate[lab]'"
        ) from None
    from cookstate.lab.labstate import Lab

    lab = Lab(args.runs, args.out, args.model, args.prompts or (), window=args.window, threads=args.threads)
    serve(lab, host=args.host, port=args.port, open_browser=args.open)
    return 0


def cmd_demo(args) -> int:
    try:
        from cookstate.export.demo import run_demo
    except ImportError as exc:
        raise CookstateError(
            f"the demo exports a model first, which needs torch and open_clip ({exc}): "
            "pip install torch==2.14.1 torchvision==0.29.1 && pip install '.[export]'"
        ) from None

    run_demo(args.out, threads=args.threads)
    return 0


def build_parser() -> argparse.ArgumentParser:
    from cookstate.runtime.base.limits import DEFAULT_THREADS
    from cookstate.runtime.method.timeseries import DEFAULT_WINDOW

    parser = argparse.ArgumentParser(prog="cookstate", description=__doc__)
    sub = parser.add_subparsers(dest="command", required=True)

    p = sub.add_parser("export", help="open_clip model -> ONNX model folder (dev machine, needs torch)")
    p.add_argument("--model", default="ViT-B-32", help="open_clip architecture (default ViT-B-32)")
    p.add_argument(
        "--model-config",
        metavar="JSON",
        help="open_clip config of an architecture open_clip lacks; the model is named after the file",
    )
    weights = p.add_mutually_exclusive_group()
    weights.add_argument(
        "--pretrained", metavar="TAG", help="open_clip tag (default openai), or 'none' for random weights"
    )
    weights.add_argument("--checkpoint", metavar="FILE", help="local open_clip state dict (.pt, .bin, .safetensors)")
    p.add_argument(
        "--pretrained-config",
        metavar="TAG|FILE.json",
        help="preprocessing (and QuickGELU) of the tag the --checkpoint was trained as, from open_clip's own "
        "table (no download), or a JSON file of open_clip preprocess keys",
    )
    p.add_argument(
        "--seed",
        type=_number_type("a whole number ≥ 0", integer=True, minimum=0),
        help="seed of random weights (--pretrained none; default 0): one command exports one model_id",
    )
    p.add_argument("--out", required=True, metavar="DIR")
    p.add_argument("--prompts", metavar="FILE", help="TOML prompt sets (default: the paper's)")
    p.add_argument("--quantize", choices=["int8"])
    p.add_argument(
        "--text-encoder",
        action=argparse.BooleanOptionalAction,
        default=True,
        help="also export the text tower, so the robot can embed new sentences (default on)",
    )
    p.add_argument(
        "--check-image", action="append", metavar="FILE", help="photograph for the ONNX-vs-torch check (repeatable)"
    )
    p.add_argument("--overwrite", action="store_true")
    p.set_defaults(func=cmd_export, writes=("out", "folder"))

    p = sub.add_parser("score", help="P(positive) of images")
    p.add_argument("model_dir")
    p.add_argument("images", nargs="+")
    p.add_argument("--region", action="append", metavar="NAME=x,y,w,h")
    p.add_argument("--json", action="store_true", help="one JSON object per line")
    _add_model_args(p)
    p.set_defaults(func=cmd_score)

    p = sub.add_parser("embed", help="add prompt sets to a model folder, torch-free")
    p.add_argument("model_dir")
    p.add_argument("--prompts", required=True, metavar="FILE")
    p.add_argument("--threads", type=THREADS, default=DEFAULT_THREADS, help="text tower threads (default auto)")
    p.set_defaults(func=cmd_embed, writes=("model_dir", "folder"))

    def window_arg(p, what: str = "SMA window in samples") -> None:
        p.add_argument("--window", type=WINDOW, default=DEFAULT_WINDOW, help=f"{what} (default {DEFAULT_WINDOW})")

    def video_args(p, out_required: bool, recognizers: bool = False):
        p.add_argument("--region", action="append", metavar="NAME=x,y,w,h")
        if recognizers:
            p.add_argument("--rate", type=RATE, help=RATE_OF_RECOGNIZERS)
        else:
            p.add_argument("--rate", type=RATE, default=DEFAULT_RATE_HZ, help="samples per second (default 10)")
        p.add_argument("--live", action="store_true", help="VIDEO is a camera index or stream URL")
        p.add_argument("--topic", metavar="NAME", help="image topic of a bag (default: its only image topic)")
        p.add_argument("--out", required=out_required, metavar="DIR")
        p.add_argument("--overwrite", action="store_true", help="replace the run --out holds already")
        p.add_argument("--timeout", type=SECONDS, metavar="SECONDS", help="stop after this long")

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
    _add_model_args(p)
    p.set_defaults(func=cmd_run, writes=("out", "folder"))

    def candidate_args(p) -> None:
        p.add_argument(
            "--prompts", action="append", metavar="FILE.toml", help="candidate prompt sets (paper.toml's shape)"
        )
        p.add_argument("--model", metavar="MODEL_DIR", help="default: the folder the stored run was encoded with")

    p = sub.add_parser(
        "select",
        help="rank prompts by LA slope: RUN_DIR... [--prompts FILE] on stored embeddings, SERIES_CSV, "
        "or MODEL_DIR VIDEO --out DIR",
        description="Rank prompts by LA slope. --int8, --require-int8, --max-pixels, --region, --rate, --live, "
        "--topic, --out, --overwrite and --timeout apply to MODEL_DIR VIDEO only (it encodes the video); "
        "--prompts, --positive/--negative, --model and --text-int8 to stored runs. A flag that does nothing for "
        "the inputs given is refused.",
    )
    p.add_argument("inputs", nargs="+", metavar="RUN_DIR|SERIES_CSV|MODEL_DIR VIDEO")
    p.add_argument("--json", action="store_true")
    p.add_argument("--top", type=COUNT, metavar="K", help="show the K best rows only (default: every row)")
    candidate_args(p)
    p.add_argument(
        "--text-int8",
        action="store_true",
        help="screen new candidates with the int8 text tower (export with --quantize int8; fewer CPU-ms a sentence, "
        "see benchmarks/lab.py), then rank the best again with fp32: per region the top K (--top, default 10) and "
        "every row that could still reach them are fp32's, the rest say 'int8 screen'. The int8 tower is checked "
        "on this CPU first; where it is not accurate here, fp32 ranks everything",
    )
    video_args(p, False)
    _add_model_args(p)
    p.set_defaults(func=cmd_select, writes=("out", "folder"))

    p = sub.add_parser("rescore", help="score new prompts on a stored run, without its video or the image encoder")
    p.add_argument("run_dir", metavar="RUN_DIR")
    p.add_argument("--out", required=True, metavar="DIR")
    p.add_argument("--overwrite", action="store_true", help="replace the run --out holds already")
    p.add_argument("--window", type=WINDOW, help="SMA window (default: the stored run's)")
    candidate_args(p)
    _add_model_args(p, image_encoder=False)
    p.set_defaults(func=cmd_rescore, writes=("out", "folder"))

    def full_window_arg(p, default: bool | None) -> None:
        p.add_argument(
            "--full-window",
            action=argparse.BooleanOptionalAction,
            default=default,
            help="a detection needs a full window of samples (the default; a recognizer file's full_window); "
            "--no-full-window lets the mean of the first few samples fire, as cookstate 0.1 did",
        )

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
    full_window_arg(p, default=True)
    p.add_argument("--out", required=True)
    p.set_defaults(func=cmd_calibrate, writes=("out", "file"))

    p = sub.add_parser("detect", help="first time the SMA reaches the threshold")
    p.add_argument("recognizer")
    p.add_argument("input", metavar="VIDEO|BAG|RUN_DIR|SERIES_CSV")
    p.add_argument("--model", metavar="MODEL_DIR", help="default: the folder the recognizer was calibrated with")
    p.add_argument("--json", action="store_true")
    p.add_argument("--ignore-first", type=NON_NEGATIVE, metavar="SECONDS")
    full_window_arg(p, default=None)
    p.add_argument("--region", metavar="NAME=x,y,w,h", help="where the recognizer's region is in this video")
    p.add_argument("--rate", type=RATE, help="samples per second (default: the rate it was calibrated at, or 10)")
    p.add_argument("--live", action="store_true")
    p.add_argument("--topic", metavar="NAME", help="image topic of a bag (default: its only image topic)")
    p.add_argument("--out", metavar="DIR", help="keep the series scored on the way")
    p.add_argument("--overwrite", action="store_true", help="replace the run --out holds already")
    p.add_argument("--timeout", type=SECONDS, metavar="SECONDS")
    p.add_argument("--positive", metavar="TEXT", help="score these sentences instead of the recognizer's prompt")
    p.add_argument("--negative", metavar="TEXT")
    _add_model_args(p, prompts=False)
    p.set_defaults(func=cmd_detect, writes=("out", "folder"))

    def parallel_args(p) -> None:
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
    p.add_argument("--retries", type=_number_type("a whole number ≥ 0", integer=True, minimum=0), default=2,
                   help="times a recording whose worker died is encoded again (default 2)")  # fmt: skip
    parallel_args(p)
    _add_model_args(p)
    p.set_defaults(func=cmd_encode, writes=("out", "folder"))

    p = sub.add_parser("evaluate", help="the paper's result table from an evaluation file")
    p.add_argument("plan", metavar="PLAN_TOML")
    p.add_argument("--model", metavar="MODEL_DIR")
    p.add_argument("--out", required=True, metavar="DIR", help="series of every video go here (reused when valid)")
    p.add_argument("--json", action="store_true")
    parallel_args(p)
    _add_model_args(p, prompts=False)
    p.set_defaults(func=cmd_evaluate, writes=("out", "folder"))

    p = sub.add_parser("plot", help="the paper's figure: P(positive), SMA, threshold, annotated/detected frames")
    p.add_argument("series", metavar="RUN_DIR|SERIES_CSV", help="a stored run's folder, or its series.csv")
    p.add_argument("--recognizer")
    p.add_argument("--annotated", type=FINITE, metavar="SECONDS")
    p.add_argument("--video", help="video to take the frames from (default: the one run.json names)")
    p.add_argument(
        "--region", metavar="NAME", help="compare the prompts scored on this region, best by LA slope marked"
    )
    p.add_argument("--top", type=COUNT, default=8, metavar="K", help="with --region: the K best by slope (default 8)")
    p.add_argument(
        "--unit-range",
        action="store_true",
        help="y from 0 to 1 (default: the curves' range; with --region, the frame's strip too)",
    )
    p.add_argument("--out", required=True)
    p.set_defaults(func=cmd_plot, writes=("out", "file"))

    p = sub.add_parser(
        "ros",
        help="the ROS 1 node: image topic in, state/event/scores out, ~start ~stop ~reload services",
        epilog="ROS remapping arguments follow the options: image:=/camera/rgb/image_rect_color "
        "state:=/inference_probability_sma/state __name:=NAME __ns:=NS",
    )

    def node_args(p) -> None:  # the options of both ROS nodes
        p.add_argument("model_dir")
        p.add_argument("--recognizer", action="append", metavar="FILE", help="watch for this change (repeatable)")
        p.add_argument("--region", action="append", metavar="NAME=x,y,w,h")
        p.add_argument("--rate", type=RATE, help=f"samples per second by header stamp; {RATE_OF_RECOGNIZERS}")
        window_arg(p, "SMA window of ~sma")
        p.add_argument(
            "--transport", choices=["raw", "compressed"], default="raw", help="image_transport (default raw)"
        )
        _add_model_args(p)

    node_args(p)
    p.set_defaults(func=cmd_ros, ros_arguments=[])
    add_ros2_parser(sub, node_args)

    p = sub.add_parser("lab", help="the prompt lab as a local web page over stored runs (pip install 'cookstate[lab]')")
    p.add_argument("runs", nargs="+", metavar="RUN_DIR", help="stored runs (run, encode); the first is the reference")
    p.add_argument("--model", metavar="MODEL_DIR", help="default: the folder the first run was encoded with")
    p.add_argument("--prompts", action="append", metavar="FILE.toml", help="candidates to rank (paper.toml's shape)")
    p.add_argument("--out", default="recognizers", metavar="DIR", help="where Save writes (default ./recognizers)")
    p.add_argument("--window", type=WINDOW, help="SMA window (default: the first run's)")
    p.add_argument(
        "--host",
        default="127.0.0.1",
        help="address to listen on (default 127.0.0.1); off loopback the URL carries a token",
    )
    p.add_argument("--port", type=_number_type("a port from 0 to 65535", integer=True, minimum=0, maximum=65535),
                   default=8765, help="0: any free port (default 8765)")  # fmt: skip
    p.add_argument("--open", action="store_true", help="open the page in the default browser")
    p.add_argument("--threads", type=THREADS, default=DEFAULT_THREADS, help="text tower threads (default auto)")
    p.set_defaults(func=cmd_lab, writes=("out", "folder"))

    p = sub.add_parser("demo", help="export (random weights if none can be had), make a sample, score it")
    p.add_argument("--out", default="cookstate-demo", metavar="DIR", help="where it writes (default cookstate-demo)")
    p.add_argument("--threads", type=THREADS, default=DEFAULT_THREADS, help="onnxruntime threads (default auto)")
    p.set_defaults(func=cmd_demo, writes=("out", "folder"))
    return parser


def _check_output(args) -> None:
    """The path the command writes (its `writes` default), refused before the model loads if it cannot be."""
    if getattr(args, "writes", None) is None:  # score, ros: nothing written
        return
    attr, kind = args.writes
    path = getattr(args, attr, None)
    if path is not None:
        check_writable_output(path, "--out" if attr == "out" else "the model folder", folder=kind == "folder")


def main(argv: list[str] | None = None) -> int:
    try:
        # SIGTERM (systemd, roslaunch) and SIGHUP end a command as Ctrl-C does, from argument parsing on
        with interrupt_on_termination():
            argv, ros_arguments = _split_ros_arguments(list(sys.argv[1:] if argv is None else argv))
            args = build_parser().parse_args(argv)
            args.ros_arguments = ros_arguments
            _check_output(args)
            if getattr(args, "max_pixels", None) is not None:
                from cookstate.runtime.frames.decode import set_max_pixels

                set_max_pixels(args.max_pixels)
            return args.func(args)
    except CookstateError as exc:
        print(f"cookstate: error: {exc}", file=sys.stderr)
        return exc.exit_code  # 2; 3 for a live source that did not open within --timeout
    except KeyboardInterrupt:
        return 130
    except OSError as exc:  # a full disk or a vanished folder mid-run: run.json has recorded it where it could
        where = f" ({exc.filename})" if exc.filename else ""
        print(f"cookstate: error: {exc.strerror or exc}{where}", file=sys.stderr)
        return 1
