"""`cookstate` command line: each command is a few lines over a function a robot program can call. Each command's
options sit beside it (`add_<command>` and `cmd_<command>`), in modules by what the commands do; common.py holds
what several share.

May import: every layer of `cookstate.runtime`, and, lazily inside the commands that need their extras,
`cookstate.export`, `cookstate.plot` and `cookstate.lab`.
"""

from __future__ import annotations

import argparse
import re
import sys

# Only light modules here and in the command modules' tops: main() installs the SIGTERM/SIGHUP handlers, so the
# heavy ones (numpy, OpenCV, onnxruntime: ~0.2 s) are imported after it, inside the commands, where a signal
# already ends the command quietly.
from cookstate.runtime.base.errors import CookstateError
from cookstate.runtime.base.files import check_writable_output
from cookstate.runtime.base.signals import interrupt_on_termination

from .batch_commands import add_encode, add_evaluate
from .extra_commands import add_demo, add_lab, add_plot
from .model_commands import add_embed, add_export, add_score
from .node_commands import NODE_COMMANDS, add_ros, add_ros2, split_ros_arguments
from .prompt_commands import add_rescore, add_select
from .record_commands import add_calibrate, add_detect, add_run
from .tune import add_tune

# each command's options are beside its cmd_<command>; this is the order `cookstate --help` lists them in
DESCRIPTION = "`cookstate` command line: each command is a few lines over a function a robot program can call."
COMMANDS = (
    add_export,
    add_score,
    add_embed,
    add_run,
    add_select,
    add_rescore,
    add_calibrate,
    add_detect,
    add_encode,
    add_evaluate,
    add_plot,
    add_ros,
    add_ros2,
    add_lab,
    add_tune,
    add_demo,
)


class _Parser(argparse.ArgumentParser):
    """argparse, taking `-1e-85` and `-.5` for numbers as it takes `-1` and `-1.5`: Python 3.11's parser reads a
    negative number in exponent form as an option (`--at -1e-85`: "expected one argument"), where 3.13's does not.
    No option of cookstate's begins with a digit, so nothing that is an option is taken for a number."""

    def __init__(self, *args, **kwargs):
        super().__init__(*args, **kwargs)
        self._negative_number_matcher = re.compile(r"^-(\d+\.?\d*|\.\d+)([eE][-+]?\d+)?$")


def build_parser() -> argparse.ArgumentParser:
    parser = _Parser(prog="cookstate", description=DESCRIPTION)
    sub = parser.add_subparsers(dest="command", required=True)
    for add_command in COMMANDS:
        add_command(sub)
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
    given = list(sys.argv[1:] if argv is None else argv)
    try:
        # SIGTERM (systemd, roslaunch) and SIGHUP end a command as Ctrl-C does, from argument parsing on
        with interrupt_on_termination():
            argv, ros_arguments = split_ros_arguments(given)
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
        return _interrupted(given)
    except OSError as exc:  # a full disk or a vanished folder mid-run: run.json has recorded it where it could
        where = f" ({exc.filename})" if exc.filename else ""
        print(f"cookstate: error: {exc.strerror or exc}{where}", file=sys.stderr)
        return 1
    except Exception as exc:
        # a signal during an import can come out wrapped: raised inside numpy's class bodies, Python reports the
        # KeyboardInterrupt as the cause of "RuntimeError: Error calling __set_name__" (seen in CI)
        if not _caused_by_interrupt(exc):
            raise
        return _interrupted(given)


def _caused_by_interrupt(exc: BaseException | None) -> bool:
    """Whether an interrupt is the direct cause of `exc`, at any depth (an error merely raised while handling one
    is not: that one is reported)."""
    seen = set()
    while exc is not None and id(exc) not in seen:
        if isinstance(exc, KeyboardInterrupt):
            return True
        seen.add(id(exc))
        exc = exc.__cause__
    return False


def _interrupted(given: list[str]) -> int:
    """A signal is how a launch system ends a node, at any moment: even before its services answer, or its arguments
    are parsed (CI once saw 130 from a SIGTERM sent as ~/start answered), so a node exits 0; any other command 130."""
    return 0 if given[:1] and given[0] in NODE_COMMANDS else 130
