"""The commands that each need an extra: plot (matplotlib), ros (ROS 1's rospy), lab (Starlette, uvicorn),
demo (the exporter's torch). Each says which to install where it is missing."""

from __future__ import annotations

import sys

from cookstate.runtime.base.errors import CookstateError
from cookstate.runtime.base.limits import DEFAULT_THREADS

from .common import (
    COUNT,
    FINITE,
    THREADS,
    number_type,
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
