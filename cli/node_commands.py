"""`cookstate ros` and `cookstate ros2`: the two ROS nodes' commands (the nodes: runtime/robot/ros1.py and ros2.py,
over robot/nodecore.py). Both take the same options (`node_args`) and are made of the same inputs (`node_inputs`);
ROS 1's remappings (`image:=/camera`) go to rospy, and ROS 2's own arguments, from `--ros-args` on, to rclpy.
"""

from __future__ import annotations

import re
from pathlib import Path

from .common import RATE, RATE_OF_RECOGNIZERS, add_model_args, given_prompts, load_model, parse_regions, window_arg

ROS_ARGS = "--ros-args"
# The node commands: a signal is how a launch system ends them, at any moment, so an interrupt is exit 0 (main)
NODE_COMMANDS = ("ros", "ros2")


def node_args(p) -> None:
    """The options of both ROS nodes."""
    p.add_argument("model_dir")
    p.add_argument("--recognizer", action="append", metavar="FILE", help="watch for this change (repeatable)")
    p.add_argument("--region", action="append", metavar="NAME=x,y,w,h")
    p.add_argument("--rate", type=RATE, help=f"samples per second by header stamp; {RATE_OF_RECOGNIZERS}")
    window_arg(p, "SMA window of ~sma")
    p.add_argument("--transport", choices=["raw", "compressed"], default="raw", help="image_transport (default raw)")
    add_model_args(p)


def node_inputs(args) -> dict:
    """What both ROS nodes are made of, from their options (node_args): the model, recognisers, regions, prompts,
    rate, window and transport, and where they came from (the node's start-up line)."""
    from cookstate.runtime.method.recognizer import Recognizer

    recognizers = [Recognizer.load(r) for r in args.recognizer or []]
    model = load_model(args)
    given = [
        *(f"--recognizer {r}" for r in args.recognizer or []),
        *(f"--region {r}" for r in args.region or []),
        *(f"--prompt {p}" for p in args.prompt or []),
        *(["--positive/--negative"] if args.positive else []),
    ]
    return {
        "model": model,
        "recognizers": recognizers,
        "regions": parse_regions(args.region),
        "prompts": given_prompts(args, model),
        "rate_hz": args.rate,
        "window": args.window,
        "transport": args.transport,
        "origin": "the command line (" + " ".join(given) + ")",
    }


def split_ros_arguments(argv: list[str]) -> tuple[list[str], list[str]]:
    """The node's own arguments apart from the middleware's: `cookstate ros ... image:=/camera/rgb __name:=pot`
    (ROS 1 remappings, to rospy), `cookstate ros2 MODEL ... --ros-args -r image:=/cam` (from `--ros-args` on, to
    rclpy, as they are). Other commands keep every argument."""
    if argv and argv[0] == "ros2":
        if ROS_ARGS not in argv:
            return argv, []
        start = argv.index(ROS_ARGS)
        return argv[:start], argv[start:]
    if not argv or argv[0] != "ros":
        return argv, []
    remapping = re.compile(r"^(__[a-z]+|[~/A-Za-z_][\w/~]*):=")
    return [a for a in argv if not remapping.match(a)], [a for a in argv if remapping.match(a)]


def cmd_ros(args) -> int:
    from cookstate.runtime.robot.ros1 import CookstateNode, import_ros

    import_ros()  # without rospy: exit 2 naming the Debian packages, before the model loads
    node = CookstateNode(**node_inputs(args), ros_argv=args.ros_arguments)
    node.spin()
    return 0


def add_ros(sub) -> None:
    p = sub.add_parser(
        "ros",
        help="the ROS 1 node: image topic in, state/event/scores out, ~start ~stop ~reload services",
        epilog="ROS remapping arguments follow the options: image:=/camera/rgb/image_rect_color "
        "state:=/inference_probability_sma/state __name:=NAME __ns:=NS",
    )
    node_args(p)
    p.set_defaults(func=cmd_ros, ros_arguments=[])


def cmd_ros2(args) -> int:
    from cookstate.runtime.robot.ros2 import CookstateNode2, import_ros2

    import_ros2()  # without rclpy: exit 2 saying how to install it, before the model loads
    node = CookstateNode2(
        **node_inputs(args),
        ros_args=args.ros_arguments,
        recognizer_files=[Path(r).stem for r in args.recognizer or []],
    )
    node.spin()  # closes the node however it ends; SIGINT and SIGTERM end it with exit 0 (NODE_COMMANDS)
    return 0


def add_ros2(sub) -> None:
    p = sub.add_parser(
        "ros2",
        help="the ROS 2 node: image topic in, state/event/scores out, ~/start ~/stop ~/reload services",
        epilog="ROS 2 arguments follow the options: --ros-args -r image:=/camera/image_raw -r __node:=NAME "
        "-p use_sim_time:=true --params-file cookstate.yaml",
    )
    node_args(p)
    p.set_defaults(func=cmd_ros2, ros_arguments=[])
