"""The commands that each need an extra: plot (matplotlib), ros (ROS 1's rospy), lab (Starlette, uvicorn),
demo (the exporter's torch). Each says which to install where it is missing."""

from __future__ import annotations

import re
import sys

from cookstate.runtime.base.errors import CookstateError
from cookstate.runtime.base.limits import DEFAULT_THREADS

from .common import (
    COUNT,
    FINITE,
    RATE,
    RATE_OF_RECOGNIZERS,
    THREADS,
    add_model_args,
    given_prompts,
    load_model,
    number_type,
    parse_regions,
    window_arg,
)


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


def add_plot(sub) -> None:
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


def cmd_ros(args) -> int:
    from cookstate.runtime.method.recognizer import Recognizer
    from cookstate.runtime.robot.ros1 import CookstateNode, import_ros

    import_ros()  # without rospy: exit 2 naming the Debian packages, before the model loads
    recognizers = [Recognizer.load(r) for r in args.recognizer or []]
    model = load_model(args)
    given = [
        *(f"--recognizer {r}" for r in args.recognizer or []),
        *(f"--region {r}" for r in args.region or []),
        *(f"--prompt {p}" for p in args.prompt or []),
        *(["--positive/--negative"] if args.positive else []),
    ]
    node = CookstateNode(
        model,
        recognizers=recognizers,
        regions=parse_regions(args.region),
        prompts=given_prompts(args, model),
        rate_hz=args.rate,
        window=args.window,
        transport=args.transport,
        ros_argv=args.ros_arguments,
        origin="the command line (" + " ".join(given) + ")",
    )
    node.spin()
    return 0


def _split_ros_arguments(argv: list[str]) -> tuple[list[str], list[str]]:
    """`cookstate ros ... image:=/camera/rgb state:=/lab/state __name:=pot`: ROS remappings go to rospy."""
    if not argv or argv[0] != "ros":
        return argv, []
    remapping = re.compile(r"^(__[a-z]+|[~/A-Za-z_][\w/~]*):=")
    return [a for a in argv if not remapping.match(a)], [a for a in argv if remapping.match(a)]


def add_ros(sub) -> None:
    p = sub.add_parser(
        "ros",
        help="the ROS 1 node: image topic in, state/event/scores out, ~start ~stop ~reload services",
        epilog="ROS remapping arguments follow the options: image:=/camera/rgb/image_rect_color "
        "state:=/inference_probability_sma/state __name:=NAME __ns:=NS",
    )
    p.add_argument("model_dir")
    p.add_argument("--recognizer", action="append", metavar="FILE", help="watch for this change (repeatable)")
    p.add_argument("--region", action="append", metavar="NAME=x,y,w,h")
    p.add_argument("--rate", type=RATE, help=f"samples per second by header stamp; {RATE_OF_RECOGNIZERS}")
    window_arg(p, "SMA window of ~sma")
    p.add_argument("--transport", choices=["raw", "compressed"], default="raw", help="image_transport (default raw)")
    add_model_args(p)
    p.set_defaults(func=cmd_ros, ros_arguments=[])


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


def add_lab(sub) -> None:
    p = sub.add_parser("lab", help="the prompt lab as a local web page over stored runs (pip install 'cookstate[lab]')")
    p.add_argument("runs", nargs="+", metavar="RUN_DIR", help="stored runs (run, encode); the first is the reference")
    p.add_argument("--model", metavar="MODEL_DIR", help="default: the folder the first run was encoded with")
    p.add_argument("--prompts", action="append", metavar="FILE.toml", help="candidates to rank (paper.toml's shape)")
    p.add_argument("--out", default="recognizers", metavar="DIR", help="where Save writes (default ./recognizers)")
    window_arg(p)  # calibrate's: the page's threshold is `calibrate --at`'s
    p.add_argument(
        "--host",
        default="127.0.0.1",
        help="address to listen on (default 127.0.0.1); off loopback the URL carries a token",
    )
    p.add_argument("--port", type=number_type("a port from 0 to 65535", integer=True, minimum=0, maximum=65535),
                   default=8765, help="0: any free port (default 8765)")  # fmt: skip
    p.add_argument("--open", action="store_true", help="open the page in the default browser")
    p.add_argument("--threads", type=THREADS, default=DEFAULT_THREADS, help="text tower threads (default auto)")
    p.set_defaults(func=cmd_lab, writes=("out", "folder"))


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


def add_demo(sub) -> None:
    p = sub.add_parser("demo", help="export (random weights if none can be had), make a sample, score it")
    p.add_argument("--out", default="cookstate-demo", metavar="DIR", help="where it writes (default cookstate-demo)")
    p.add_argument("--threads", type=THREADS, default=DEFAULT_THREADS, help="onnxruntime threads (default auto)")
    p.set_defaults(func=cmd_demo, writes=("out", "folder"))
