"""`cookstate ros2`: the ROS 2 node's command (the node: runtime/robot/ros2.py). Its options are `cookstate ros`'s
(the parser's `node_args`); ROS 2's own arguments follow `--ros-args` and go to rclpy as they are."""

from __future__ import annotations

from pathlib import Path

ROS_ARGS = "--ros-args"


def add_ros2_parser(sub, node_args) -> None:
    p = sub.add_parser(
        "ros2",
        help="the ROS 2 node: image topic in, state/event/scores out, ~/start ~/stop ~/reload services",
        epilog="ROS 2 arguments follow the options: --ros-args -r image:=/camera/image_raw -r __node:=NAME "
        "-p use_sim_time:=true --params-file cookstate.yaml",
    )
    node_args(p)
    p.set_defaults(func=cmd_ros2, ros_arguments=[])


def split_ros2_arguments(argv: list[str]) -> tuple[list[str], list[str]]:
    """`cookstate ros2 MODEL ... --ros-args -r image:=/cam`: from `--ros-args` on, the arguments are rclpy's."""
    if ROS_ARGS not in argv:
        return argv, []
    start = argv.index(ROS_ARGS)
    return argv[:start], argv[start:]


def cmd_ros2(args) -> int:
    from cookstate.runtime.robot.ros2 import CookstateNode2, import_ros2

    import_ros2()  # without rclpy: exit 2 saying how to install it, before the model loads
    node = CookstateNode2(
        **node_inputs(args),
        ros_args=args.ros_arguments,
        recognizer_files=[Path(r).stem for r in args.recognizer or []],
    )
    try:
        node.spin()  # closes the node however it ends
    except KeyboardInterrupt:  # SIGINT, and SIGTERM (interrupt_on_termination): a clean end, as rospy's is
        pass
    return 0


def node_inputs(args) -> dict:
    """What both ROS nodes are made of, from `cookstate ros`'s options (node_args): the model, recognisers,
    regions, prompts, rate, window and transport, and where they came from (the node's start-up line)."""
    from cookstate.cli import _model, _prompts, _regions
    from cookstate.runtime.method.recognizer import Recognizer

    recognizers = [Recognizer.load(r) for r in args.recognizer or []]
    model = _model(args)
    given = [
        *(f"--recognizer {r}" for r in args.recognizer or []),
        *(f"--region {r}" for r in args.region or []),
        *(f"--prompt {p}" for p in args.prompt or []),
        *(["--positive/--negative"] if args.positive else []),
    ]
    return {
        "model": model,
        "recognizers": recognizers,
        "regions": _regions(args.region),
        "prompts": _prompts(args, model),
        "rate_hz": args.rate,
        "window": args.window,
        "transport": args.transport,
        "origin": "the command line (" + " ".join(given) + ")",
    }
