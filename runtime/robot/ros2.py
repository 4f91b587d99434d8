"""`cookstate ros2`: the ROS 2 node, a thin adapter over NodeCore and Monitor (the only module that imports rclpy).

The ROS 1 node's contract in ROS 2 form. In: `image` (sensor_msgs/msg/Image) or, with `--transport compressed`,
`image/compressed` (CompressedImage, named as image_transport names it: a remap of `image` moves it too),
sampled by header stamp. Out: `state` (std_msgs/msg/String, a recogniser's positive sentence once per arming),
`~/event` (JSON), `~/scores` and `~/sma` (Float32MultiArray [region, prompt]), `~/debug_image` (drawn only while
subscribed), `/diagnostics` (diagnostic_msgs/msg/DiagnosticArray, once a second: OK at pace, WARN behind it,
ERROR when frames stop or fail). Services (std_srvs/srv/Trigger): `~/start` arms, `~/stop` pauses, `~/reload`
applies the parameters again (and arms), `~/stats` says what was scored and dropped (JSON).

QoS: the camera subscription is best-effort with a depth of 1, which matches best-effort and reliable
publishers alike (a reliable publisher may send to a best-effort subscriber, not the other way round), and the
newest frame wins; every output is reliable (a state message must not be lost), depth 10, the debug image 1.

Configuration is ROS 2 parameters, declared with descriptors: `regions.NAME` = [x, y, w, h] and one parameter
per recogniser field, `recognizers.NAME.FIELD` (nodecore.PARAM_KEYS; `recognizers.NAME.threshold` in [0, 1]).
A set of them is applied at once, through the parameter callback: a bad value is refused with the reason, and
the running configuration stays. Stamps come from header.stamp; the node's own timers (diagnostics, stall
detection) run on the node's clock, so `use_sim_time` with a /clock publisher drives them. SIGINT and SIGTERM
end it (exit 0); FAILURES_TO_END frames in a row that fail end it with exit 1, for a launch system's respawn.
"""

from __future__ import annotations

import json
import threading
from types import SimpleNamespace
from typing import Any, Sequence

from ..base.errors import CookstateError, NodeFailed
from ..base.limits import MAX_WINDOW
from ..frames.rosimage import COMPRESSED_TYPE, stamp_ns
from ..method.recognizer import Recognizer
from ..towers.preprocess import Region
from ..towers.prompts import PromptPair
from ..view.debugview import draw_overlay
from .monitor import Sample
from .nodecore import (
    DIAGNOSTIC_NAME,
    DIAGNOSTIC_PERIOD_S,
    PARAM_KEYS,
    NodeCore,
    camera_topic,
    recognizer_from_fields,
    recognizer_param,
)

NODE_NAME = "cookstate"
ROS2_PACKAGES = "ros-rclpy[fastrtps] ros-std-msgs ros-sensor-msgs ros-std-srvs ros-diagnostic-msgs ros-rcl-interfaces"
OUTPUT_DEPTH = 10
# each recogniser field's parameter type (rcl_interfaces/msg/ParameterType's names)
FIELD_TYPES = {
    "prompt": "PARAMETER_STRING",
    "positive": "PARAMETER_STRING",
    "negative": "PARAMETER_STRING",
    "threshold": "PARAMETER_DOUBLE",
    "region": "PARAMETER_STRING",
    "window": "PARAMETER_INTEGER",
    "discrete": "PARAMETER_BOOL",
    "ignore_first": "PARAMETER_DOUBLE",
    "full_window": "PARAMETER_BOOL",
    "model": "PARAMETER_STRING",
    "rate_hz": "PARAMETER_DOUBLE",
    "ensemble": "PARAMETER_STRING",  # its weighted pairs as JSON text, as a recogniser file holds them
}
assert set(FIELD_TYPES) == set(PARAM_KEYS), "every recogniser field has its parameter type"


def import_ros2() -> SimpleNamespace:
    """rclpy and the message classes the node uses, as one namespace; a clear error where ROS 2 is missing."""
    try:
        import rclpy
        from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
        from rcl_interfaces.msg import (
            FloatingPointRange,
            IntegerRange,
            ParameterDescriptor,
            ParameterType,
            SetParametersResult,
        )
        from rclpy.exceptions import ParameterException
        from rclpy.executors import SingleThreadedExecutor
        from rclpy.qos import HistoryPolicy, QoSProfile, ReliabilityPolicy
        from rclpy.signals import SignalHandlerOptions
        from sensor_msgs.msg import CompressedImage, Image
        from std_msgs.msg import Float32MultiArray, MultiArrayDimension, String
        from std_srvs.srv import Trigger
    except ImportError as exc:
        raise CookstateError(
            f"cookstate ros2 needs ROS 2's rclpy and messages ({exc}). In a plain Python 3.11 venv: "
            f"pip install 'cookstate[ros2]' (that is: {ROS2_PACKAGES}); on a robot with ROS 2 from apt, source "
            "/opt/ros/<distro>/setup.bash first and make the venv with --system-site-packages (docs/robot.md)"
        ) from None
    return SimpleNamespace(
        rclpy=rclpy,
        DiagnosticArray=DiagnosticArray,
        DiagnosticStatus=DiagnosticStatus,
        KeyValue=KeyValue,
        FloatingPointRange=FloatingPointRange,
        IntegerRange=IntegerRange,
        ParameterDescriptor=ParameterDescriptor,
        ParameterType=ParameterType,
        SetParametersResult=SetParametersResult,
        SingleThreadedExecutor=SingleThreadedExecutor,
        ParameterException=ParameterException,
        HistoryPolicy=HistoryPolicy,
        QoSProfile=QoSProfile,
        ReliabilityPolicy=ReliabilityPolicy,
        SignalHandlerOptions=SignalHandlerOptions,
        CompressedImage=CompressedImage,
        Image=Image,
        Float32MultiArray=Float32MultiArray,
        MultiArrayDimension=MultiArrayDimension,
        String=String,
        Trigger=Trigger,
    )


def regions_from_params(values: dict[str, Any]) -> list[Region]:
    """`regions.NAME` = [x, y, w, h] (the prefix taken off: {NAME: box})."""
    return [Region.from_box(name, list(box), f"parameter regions.{name}") for name, box in values.items()]


def recognizers_from_params(values: dict[str, Any], regions: Sequence[Region]) -> list[Recognizer]:
    """`recognizers.NAME.FIELD` (the prefix taken off: {"NAME.FIELD": value}), one recogniser per NAME."""
    fields: dict[str, dict[str, Any]] = {}
    for key, value in values.items():
        name, dot, field_name = key.rpartition(".")
        if not dot or not name:
            raise CookstateError(
                f"parameter recognizers.{key} must be recognizers.NAME.FIELD ({', '.join(PARAM_KEYS)})"
            )
        if field_name == "ensemble" and isinstance(value, str):
            try:
                value = json.loads(value)
            except json.JSONDecodeError as exc:
                raise CookstateError(f"parameter recognizers.{key} must be JSON (an ensemble's pairs): {exc}") from None
        fields.setdefault(name, {})[field_name] = value
    boxes = {r.name: r.box for r in regions}
    return [recognizer_from_fields(item, f"parameters recognizers.{name}.*", boxes) for name, item in fields.items()]


def recognizer_names(recognizers: Sequence[Recognizer], names: Sequence[str]) -> list[str]:
    """Parameter names for recognisers given as files (`names`: their file stems), made unique."""
    chosen: list[str] = []
    for number, recognizer in enumerate(recognizers):
        stem = names[number] if number < len(names) else f"recognizer{number}"
        base = "".join(c if c.isalnum() or c == "_" else "_" for c in stem) or f"recognizer{number}"
        name, suffix = base, 2
        while name in chosen:
            name, suffix = f"{base}_{suffix}", suffix + 1
        chosen.append(name)
    return chosen


class CookstateNode2:
    def __init__(
        self,
        model,
        recognizers: Sequence[Recognizer],
        regions: Sequence[Region],
        prompts: Sequence[str | PromptPair],
        rate_hz: float | None,
        window: int,
        transport: str,
        ros_args: Sequence[str] = (),
        recognizer_files: Sequence[str] = (),
        origin: str = "arguments",
    ):
        """`ros_args`: `--ros-args ...` as ROS 2 takes them (remapping, `-p`, `--params-file`). Given no
        recognisers, regions or prompts, the node takes its configuration from its parameters (a params file,
        `-p`); else it declares the parameters from what it was given. `recognizer_files`: the files the
        recognisers came from, whose stems name their parameters."""
        self.ros = ros = import_ros2()
        self.model = model
        # SIGINT and SIGTERM are the command's (KeyboardInterrupt in the main thread, which ends the node cleanly)
        ros.rclpy.init(args=[NODE_NAME, *ros_args], signal_handler_options=ros.SignalHandlerOptions.NO)
        try:
            self.node = node = ros.rclpy.create_node(NODE_NAME, automatically_declare_parameters_from_overrides=True)
            given = {
                "regions": node.get_parameters_by_prefix("regions"),
                "recognizers": node.get_parameters_by_prefix("recognizers"),
            }
            from_params = not recognizers and not regions and not prompts and bool(given["recognizers"])
            if from_params:
                origin = f"the parameters of {node.get_fully_qualified_name()} (a params file or -p)"
                values = {prefix: {k: p.value for k, p in params.items()} for prefix, params in given.items()}
                regions = regions_from_params(values["regions"])
                recognizers = recognizers_from_params(values["recognizers"], regions)
            for prefix, params in given.items():  # declared again below, with descriptors
                for key in params:
                    node.undeclare_parameter(f"{prefix}.{key}")
            image_topic, message_type = camera_topic(node.resolve_topic_name("image"), transport)
            message_class = ros.CompressedImage if message_type == COMPRESSED_TYPE else ros.Image
            self.image_topic = image_topic
            self.core = core = NodeCore(
                model,
                recognizers,
                regions,
                prompts,
                rate_hz,
                window,
                image_topic,
                message_type,
                self._log,
                now=lambda: node.get_clock().now().nanoseconds / 1e9,
                command="cookstate ros2",
            )
            self.monitor = core.monitor
            if from_params:  # in the order recognizers_from_params made them
                names = list(dict.fromkeys(key.rpartition(".")[0] for key in given["recognizers"]))
            else:
                names = recognizer_names(self.monitor.recognizers, recognizer_files)
            self._declare(names)
            node.add_on_set_parameters_callback(self._on_set_parameters)
            self._make_endpoints(message_class)
        except BaseException:
            self.close()
            raise
        core.started(origin)

    def _make_endpoints(self, message_class) -> None:
        ros, node = self.ros, self.node
        reliable = ros.QoSProfile(
            depth=OUTPUT_DEPTH, history=ros.HistoryPolicy.KEEP_LAST, reliability=ros.ReliabilityPolicy.RELIABLE
        )
        newest = ros.QoSProfile(
            depth=1, history=ros.HistoryPolicy.KEEP_LAST, reliability=ros.ReliabilityPolicy.RELIABLE
        )
        camera = ros.QoSProfile(
            depth=1, history=ros.HistoryPolicy.KEEP_LAST, reliability=ros.ReliabilityPolicy.BEST_EFFORT
        )
        self.state = node.create_publisher(ros.String, "state", reliable)
        self.event = node.create_publisher(ros.String, "~/event", reliable)
        self.scores = node.create_publisher(ros.Float32MultiArray, "~/scores", reliable)
        self.sma = node.create_publisher(ros.Float32MultiArray, "~/sma", reliable)
        self.debug = node.create_publisher(ros.Image, "~/debug_image", newest)
        self.diagnostics = node.create_publisher(ros.DiagnosticArray, "/diagnostics", reliable)
        # services and parameter changes share the node's default group: one at a time, never during another
        for name, action in (
            ("start", self.core.start),
            ("stop", self.core.stop),
            ("reload", self._reload),
            ("stats", self.core.stats),
        ):
            node.create_service(ros.Trigger, f"~/{name}", self._trigger(action))
        node.create_subscription(message_class, self.image_topic, self._on_image, camera)
        node.create_timer(DIAGNOSTIC_PERIOD_S, self._diagnose)  # the node's clock: sim time too
        # One thread runs every callback (the frames are scored on a thread of their own): rclpy's multi-threaded
        # executor polled its futures while a callback of a busy group (a 1080p JPEG's decode) was ready, at ~90 %
        # of a core, and the node then scored 10-37 of 300 ticks at 1080p. The callbacks here are short.
        self.executor = ros.SingleThreadedExecutor()
        self.executor.add_node(node)

    def _log(self, level: str, message: str) -> None:
        # one call site per severity: rclpy's logger refuses one site that logs at several
        logger = self.node.get_logger()
        if level == "info":
            logger.info(message)
        elif level == "warn":
            logger.warning(message)
        elif level == "error":
            logger.error(message)
        else:
            logger.fatal(message)

    # -- parameters --------------------------------------------------------------------------------
    def _declare(self, names: Sequence[str]) -> None:
        """The running configuration as parameters with descriptors, so `ros2 param describe` says each; a value
        its descriptor refuses (a threshold outside [0, 1], from a file or a params file) is a CookstateError."""
        ros = self.ros
        declared = []
        for region in self.monitor.regions:
            description = f"region {region.name}: [x, y, w, h] in pixels of the frame"
            descriptor = ros.ParameterDescriptor(
                type=ros.ParameterType.PARAMETER_INTEGER_ARRAY, description=description
            )
            declared.append((f"regions.{region.name}", list(region.box), descriptor))
        for name, recognizer in zip(names, self.monitor.recognizers):
            for field_name, value in recognizer_param(recognizer).items():
                descriptor = ros.ParameterDescriptor(
                    type=getattr(ros.ParameterType, FIELD_TYPES[field_name]),
                    description=f"recogniser {name}: its {field_name} (as in a recogniser file)",
                )
                if field_name == "threshold":  # an SMA of P(positive): a threshold beyond [0, 1] never fires
                    descriptor.floating_point_range = [ros.FloatingPointRange(from_value=0.0, to_value=1.0)]
                elif field_name == "window":
                    descriptor.integer_range = [ros.IntegerRange(from_value=1, to_value=MAX_WINDOW, step=1)]
                if FIELD_TYPES[field_name] == "PARAMETER_DOUBLE":
                    value = float(value)
                elif field_name == "ensemble":
                    value = json.dumps(value)
                declared.append((f"recognizers.{name}.{field_name}", value, descriptor))
        for name, value, descriptor in declared:
            try:
                self.node.declare_parameter(name, value, descriptor)
            except ros.ParameterException as exc:
                raise CookstateError(f"parameter {name}: {exc}") from None

    def _configuration_of(self, changed: Sequence[Any] = ()) -> tuple[list[Region], list[Recognizer]]:
        """Regions and recognisers from the declared parameters, `changed` (rclpy Parameters) over them."""
        values: dict[str, dict[str, Any]] = {"regions": {}, "recognizers": {}}
        for prefix in values:
            values[prefix] = {k: p.value for k, p in self.node.get_parameters_by_prefix(prefix).items()}
        for parameter in changed:
            prefix, _, key = parameter.name.partition(".")
            if prefix in values:
                values[prefix][key] = parameter.value
        regions = regions_from_params(values["regions"])
        return regions, recognizers_from_params(values["recognizers"], regions)

    def _on_set_parameters(self, parameters):
        """Applied together or not at all: a refusal says why, and the running configuration stays."""
        if not any(p.name.partition(".")[0] in ("regions", "recognizers") for p in parameters):
            return self.ros.SetParametersResult(successful=True)
        try:
            regions, recognizers = self._configuration_of(parameters)
            self.core.reconfigure(recognizers, regions)
        except CookstateError as exc:
            self.core.say("warn", f"parameters refused: {exc}; the running configuration stays")
            return self.ros.SetParametersResult(successful=False, reason=str(exc))
        self.core.say("info", f"parameters applied: {self.core.configuration()}")
        return self.ros.SetParametersResult(successful=True)

    # -- control -----------------------------------------------------------------------------------
    def _trigger(self, action):
        def handle(_request, response):
            try:
                response.message, response.success = action(), True
            except CookstateError as exc:
                self.core.say("warn", str(exc))
                response.message, response.success = str(exc), False
            return response

        return handle

    def _reload(self) -> str:
        regions, recognizers = self._configuration_of()
        self.core.reconfigure(recognizers, regions)
        self.core.say("info", f"reloaded from the parameters: {self.core.configuration()}")
        return f"reloaded {len(recognizers)} recognizers on {len(self.monitor.regions)} regions; armed"

    # -- frames ------------------------------------------------------------------------------------
    def _on_image(self, message) -> None:
        self.core.on_image(message, stamp_ns(message.header), self.node.get_clock().now().nanoseconds)

    def spin(self) -> None:
        """Callbacks on the main thread (the executor's, as rclpy's own spin has them), frames scored on one
        thread of their own; until SIGINT/SIGTERM (KeyboardInterrupt here) or frames that keep failing
        (NodeFailed: exit 1). The node is closed either way, the frame thread first."""
        self.core.say("info", f"waiting for the first frame on {self.image_topic}")
        ended: list[NodeFailed] = []
        stopping = threading.Event()
        frames = threading.Thread(target=self._score_frames, args=(stopping, ended), name="cookstate-frames")
        frames.start()
        try:
            while frames.is_alive():
                self.executor.spin_once(timeout_sec=0.25)
        finally:
            stopping.set()
            frames.join()
            self.close()
        if ended:
            raise ended[0]

    def _score_frames(self, stopping: threading.Event, ended: list) -> None:
        """The frame thread: score the newest kept frame, publish; a NodeFailed ends it (put in `ended`)."""
        try:
            while not stopping.is_set():
                pending = self.core.next_frame()
                if pending is None:
                    continue
                ticket, message = pending
                # a region no recogniser watches is encoded only while someone reads its scores
                read = any(p.get_subscription_count() > 0 for p in (self.scores, self.sma, self.debug))
                self.core.score(ticket, read, lambda sample: self._publish(sample, ticket.image, message.header))
        except NodeFailed as failed:
            ended.append(failed)

    def close(self) -> None:
        """Ends the callbacks, the node and ROS 2's context (each at most once)."""
        executor = getattr(self, "executor", None)
        if executor is not None:
            executor.shutdown(timeout_sec=1.0)
            self.executor = None
        node = getattr(self, "node", None)
        if node is not None:
            node.destroy_node()
            self.node = None
        if self.ros.rclpy.ok():
            self.ros.rclpy.shutdown()

    # -- health and outputs ------------------------------------------------------------------------
    def _diagnose(self) -> None:
        """/diagnostics, once a DIAGNOSTIC_PERIOD_S of the node's clock: NodeCore.diagnose's verdict."""
        ros = self.ros
        self.core.say_the_pace()
        level, summary, values = self.core.diagnose()
        status = ros.DiagnosticStatus(
            level=getattr(ros.DiagnosticStatus, level),
            name=f"{self.node.get_fully_qualified_name().lstrip('/')}: {DIAGNOSTIC_NAME}",
            message=summary,
            hardware_id="none",  # software: no device of its own
            values=[ros.KeyValue(key=key, value=value) for key, value in values],
        )
        array = ros.DiagnosticArray(status=[status])
        array.header.stamp = self.node.get_clock().now().to_msg()
        self.diagnostics.publish(array)

    def _publish(self, sample: Sample, frame, header) -> None:
        for event in sample.events:
            self.state.publish(self.ros.String(data=event.positive))
            self.event.publish(self.ros.String(data=self.core.event_record(event, sample)))
            self.core.say("info", f"{event.positive!r} on {event.region} at t={event.t:.2f} s ({event.prompt})")
        self.scores.publish(self._array(sample.scores.p_pos, sample))
        self.sma.publish(self._array(sample.sma, sample))
        if self.debug.get_subscription_count() > 0:
            self.debug.publish(self._debug_image(sample, frame, header))

    def _array(self, values, sample: Sample):
        array = self.ros.Float32MultiArray()
        array.layout.dim = [
            self.ros.MultiArrayDimension(label=label, size=size, stride=stride)
            for label, size, stride in self.core.array_layout(sample)
        ]
        array.data = [float(v) for v in values.ravel()]
        return array

    def _debug_image(self, sample: Sample, frame, header):
        """The drawing, stamped with the input frame's header (stamp and frame_id), as image pipelines expect."""
        image = draw_overlay(frame, sample.drawing)
        height, width = image.shape[:2]
        message = self.ros.Image(height=height, width=width, encoding="bgr8", step=width * 3)
        message.header = header
        message.data = image.tobytes()
        return message
