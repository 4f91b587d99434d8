"""What the commands share: argparse types with the limits' ranges, the model's and the video's flags, and the
small steps every command over a model, a video or a stored run takes.

Only light modules at the top (cli/__init__.py imports this before main() installs its signal handlers): each
heavy one (numpy, OpenCV, onnxruntime) is imported inside the function that needs it.
"""

from __future__ import annotations

import argparse
import math

from cookstate.runtime.base.errors import CookstateError
from cookstate.runtime.base.limits import MAX_RATE_HZ, MAX_SECONDS, MAX_THREADS, MAX_WINDOW
from cookstate.runtime.frames.ticks import DEFAULT_RATE_HZ


def number_type(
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
FINITE = number_type("a finite number")
SECONDS = number_type(f"a number of seconds > 0 and ≤ {MAX_SECONDS:g}", positive=True, maximum=MAX_SECONDS)
NON_NEGATIVE = number_type(f"a number of seconds ≥ 0 and ≤ {MAX_SECONDS:g}", minimum=0, maximum=MAX_SECONDS)
RATE = number_type(f"a number of Hz > 0 and ≤ {MAX_RATE_HZ:g}", positive=True, maximum=MAX_RATE_HZ)
WINDOW = number_type(f"a whole number from 1 to {MAX_WINDOW}", integer=True, minimum=1, maximum=MAX_WINDOW)
COUNT = number_type("a whole number ≥ 1", integer=True, minimum=1)
_THREAD_COUNT = number_type(
    f"a whole number from 1 to {MAX_THREADS} or 'auto'", integer=True, minimum=1, maximum=MAX_THREADS
)


def THREADS(text: str):  # noqa: N802 (an argparse type, named like the others)
    """--threads: a whole number ≥ 1, or "auto" (measured at start-up, see session.EncoderSession)."""
    from cookstate.runtime.base.limits import AUTO

    return AUTO if text == AUTO else _THREAD_COUNT(text)


RATE_OF_RECOGNIZERS = "samples per second (default: the rate its recognizers were calibrated at, or 10)"


def window_arg(p, what: str = "SMA window in samples") -> None:
    from cookstate.runtime.method.timeseries import DEFAULT_WINDOW

    p.add_argument("--window", type=WINDOW, default=DEFAULT_WINDOW, help=f"{what} (default {DEFAULT_WINDOW})")


def video_args(p, out_required: bool, recognizers: bool = False) -> None:
    """The flags of a command that samples a video (run, select MODEL_DIR VIDEO)."""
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


def add_model_args(p, prompts: bool = True, image_encoder: bool = True) -> None:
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


def parse_regions(texts) -> list:
    """`--region NAME=x,y,w,h` arguments as Regions."""
    from cookstate.runtime.towers.preprocess import Region

    return [Region.parse(text) for text in texts or []]


def load_model(args):
    """The model folder `args.model_dir` with the image encoder the flags ask for."""
    from cookstate.runtime.towers.framepath import Model

    return Model(
        args.model_dir, precision="int8" if args.int8 else "fp32", threads=args.threads, require_int8=args.require_int8
    )


def given_prompts(args, model) -> list:
    """--prompt names, then the --positive/--negative pairs as the model's ad-hoc prompts."""
    prompts = list(args.prompt or [])
    positives, negatives = args.positive or [], args.negative or []
    if len(positives) != len(negatives):
        raise CookstateError("give --positive and --negative in pairs (one --negative per --positive)")
    prompts += [model.adhoc_pair(p, n) for p, n in zip(positives, negatives)]
    return prompts


def open_given_source(args):
    """The source `args.video` names, sampled at --rate (a bag's --topic, a --live camera or stream)."""
    from cookstate.runtime.frames.sources import open_source

    # a camera or stream that does not open within --timeout is a timeout (exit 3), not a 30 s hang
    timeout = getattr(args, "timeout", None)
    return open_source(args.video, rate_hz=args.rate, live=args.live, topic=args.topic, open_timeout_s=timeout)


def read_table(path):
    """A stored run's series (its folder or its series.csv)."""
    from cookstate.runtime.stored.seriescsv import read_series

    return read_series(path)


def print_json(obj) -> None:
    from cookstate.runtime.base.files import json_text

    print(json_text(obj, "the output"), flush=True)


def video_flags(args) -> list[tuple[str, object]]:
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


def refuse_unused(flags: list[tuple[str, object]], applies_to: str, source: str) -> None:
    """A flag given where it would do nothing is refused, naming it, rather than silently dropped."""
    ignored = [flag for flag, given in flags if given]
    if ignored:
        raise CookstateError(
            f"{', '.join(ignored)} appl{'ies' if len(ignored) == 1 else 'y'} to {applies_to}; {source}: "
            f"drop {', '.join(ignored)}"
        )
