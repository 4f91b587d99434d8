"""`cookstate ros`: the ROS 1 node, a thin adapter over Monitor (the only module that imports rospy).

In: `image` (sensor_msgs/Image) or `image/compressed` (sensor_msgs/CompressedImage), sampled by header stamp.
Out: `state` (std_msgs/String, the lab's contract: a recogniser's positive sentence once per arming),
`~event` (JSON), `~scores` and `~sma` (Float32MultiArray [region, prompt]), `~debug_image` (while watched).
Control (std_srvs/Trigger): `~start` arms, `~stop` pauses, `~reload` re-reads `~recognizers` and `~regions`,
`~stats` says how many ticks were scored and why the others were dropped, the scored rate, the threads and
the encoder that run and the regions encoded (JSON); `/diagnostics` (diagnostic_updater) says OK at pace, WARN
behind it, ERROR when frames stop or fail; `~region/NAME`
(sensor_msgs/RegionOfInterest) re-aims a region live. The parameters are the robot program's: the node writes
them once, at start-up, where it was configured by flags, and never per frame, per ROI or per reload.
Services answer without waiting for the frame thread. Frames are sampled as every source samples them
(sampling.Sampler, through Monitor.offer): a frame on a tick is decoded on the subscriber thread, and only one
that decoded takes the tick. A frame that fails is skipped and logged (throttled); FAILURES_TO_END in a row end
the node with an error (exit 1), and so does a master that is gone, so roslaunch's `respawn` can act: one that
answers but no longer knows the node (roscore restarted) at once (two polls), one that does not answer after
`~master_timeout` seconds (MASTER_SILENT_S: a busy or remote master's blip costs no reload and no re-arm).
"""

from __future__ import annotations

import signal
import threading
import time
import xmlrpc.client
from types import SimpleNamespace
from typing import Any, Sequence, cast

from ..base.errors import CookstateError
from ..base.files import check_number
from ..frames.rosimage import COMPRESSED_TYPE, stamp_ns
from ..method.recognizer import Recognizer
from ..towers.preprocess import Region
from ..towers.prompts import PromptPair
from ..view.debugview import draw_overlay
from .monitor import Sample
from .nodecore import (
    DIAGNOSTIC_NAME,
    DIAGNOSTIC_PERIOD_S,
    NodeCore,
    camera_topic,
    recognizer_from_fields,
    recognizer_param,
)

ROS_PACKAGES = (
    "python3-rospy python3-sensor-msgs python3-std-msgs python3-std-srvs python3-roslaunch "
    "python3-rostopic python3-rosservice python3-diagnostic-updater python3-diagnostic-msgs"
)
RECEIVE_BUFFER = 2 * 1920 * 1080 * 4  # two 1080p BGRA frames: rospy's default (64 KiB) makes a backlog
MASTER_POLL_S = 0.5  # how often the node asks the master whether it still knows the node
MASTER_TIMEOUT_S = 1.0  # a master that takes longer to answer does not answer
MASTER_FORGOT_POLLS = 2  # a master that answers but no longer knows the node, this many polls in a row: it ends
MASTER_SILENT_S = 10.0  # `~master_timeout`'s default: a master that does not answer this long ends the node


def import_ros() -> SimpleNamespace:
    """rospy and the message classes the node uses, as one namespace; a clear error where ROS is missing."""
    try:
        import diagnostic_updater
        import rospy
        from diagnostic_msgs.msg import DiagnosticStatus
        from sensor_msgs import msg as sensor_msgs
        from std_msgs import msg as std_msgs
        from std_srvs import srv as std_srvs
    except ImportError as exc:
        raise CookstateError(
            f"cookstate ros needs ROS 1's rospy and messages ({exc}). On Debian: apt-get install {ROS_PACKAGES}, "
            "then make the venv with /usr/bin/python3 -m venv --system-site-packages; on ROS Noetic, source "
            "/opt/ros/noetic/setup.bash first (see the README)"
        ) from None
    return SimpleNamespace(
        rospy=rospy,
        Image=sensor_msgs.Image,
        CompressedImage=sensor_msgs.CompressedImage,
        RegionOfInterest=sensor_msgs.RegionOfInterest,
        String=std_msgs.String,
        Float32MultiArray=std_msgs.Float32MultiArray,
        MultiArrayDimension=std_msgs.MultiArrayDimension,
        Trigger=std_srvs.Trigger,
        TriggerResponse=std_srvs.TriggerResponse,
        diagnostic_updater=diagnostic_updater,
        DiagnosticStatus=DiagnosticStatus,
    )


def regions_from_param(value) -> list[Region]:
    """`~regions`: a list of {name: NAME, box: [x, y, w, h]}, which `rosparam set` replaces as a whole; or the
    older {name: [x, y, w, h]}, which `rosparam set` merges into what is there (names not given stay)."""
    if isinstance(value, dict):
        return [Region.from_box(name, box, f"~regions/{name}") for name, box in value.items()]
    if not isinstance(value, list):
        raise CookstateError(f"~regions must be a list of {{name: NAME, box: [x, y, w, h]}}, got {value!r}")
    regions = []
    for number, item in enumerate(value):
        where = f"~regions[{number}]"
        if not isinstance(item, dict) or set(item) != {"name", "box"} or not isinstance(item["name"], str):
            raise CookstateError(f"{where} must be {{name: NAME, box: [x, y, w, h]}}, got {item!r}")
        regions.append(Region.from_box(item["name"], item["box"], where))
    return regions


def regions_param(regions: Sequence[Region]) -> list[dict]:
    """What the node writes to `~regions`: the list form, so writing it replaces every region."""
    return [{"name": r.name, "box": list(r.box)} for r in regions]


def recognizers_from_param(value, regions: Sequence[Region]) -> list[Recognizer]:
    """`~recognizers`: a list of objects with the recogniser file's keys; boxes come from `~regions`."""
    if not isinstance(value, list):
        raise CookstateError(f"~recognizers must be a list of objects, got {value!r}")
    boxes = {r.name: r.box for r in regions}
    return [recognizer_from_fields(item, f"~recognizers[{number}]", boxes) for number, item in enumerate(value)]


class CookstateNode:
    def __init__(
        self,
        model,
        recognizers: Sequence[Recognizer],
        regions: Sequence[Region],
        prompts: Sequence[str | PromptPair],
        rate_hz: float | None,
        window: int,
        transport: str,
        ros_argv: Sequence[str] = (),
        origin: str = "arguments",
    ):
        """`origin`: where the recognisers, regions and prompts given came from (logged at start: the CLI says
        which files and flags); given none, the node takes `~regions` and `~recognizers` from the parameter
        server. `rate_hz`: None for the rate the recognisers were calibrated at (or 10); a recogniser calibrated
        at another than the rate used is warned about."""
        self.ros = ros = import_ros()
        self.rospy = rospy = ros.rospy
        self.model = model
        try:
            rospy.init_node("cookstate", argv=["cookstate", *ros_argv])  # waits for the master
        except rospy.ROSInitException:
            if rospy.is_shutdown():  # SIGINT/SIGTERM while waiting for roscore: end quietly
                raise KeyboardInterrupt from None
            raise
        signal.signal(signal.SIGHUP, lambda *_: rospy.signal_shutdown("SIGHUP"))  # rospy handles INT and TERM
        from_params = not recognizers and not regions and not prompts and rospy.has_param("~recognizers")
        if from_params:
            origin = (
                f"the parameter server ({rospy.resolve_name('~regions')}, {rospy.resolve_name('~recognizers')}: "
                "set by a launch file or a robot program, or left on roscore by an earlier run; "
                f"`rosparam delete {rospy.get_name()}` clears them)"
            )
            regions = regions_from_param(rospy.get_param("~regions", []))
            recognizers = recognizers_from_param(rospy.get_param("~recognizers"), regions)
        image_topic, message_type = camera_topic(rospy.resolve_name("image"), transport)
        self.image_topic = image_topic
        message_class = ros.CompressedImage if message_type == COMPRESSED_TYPE else ros.Image
        self.core = core = NodeCore(
            model, recognizers, regions, prompts, rate_hz, window, image_topic, message_type, self._log
        )
        self.monitor = core.monitor
        if not from_params:  # configured by flags: `rosparam get` shows it and a robot program edits it
            self._publish_params()
        self._region_subscribers: dict[str, Any] = {}
        self._master_timeout_s = check_number(
            rospy.get_param("~master_timeout", MASTER_SILENT_S), rospy.resolve_name("~master_timeout"), positive=True
        )

        self.state = rospy.Publisher("state", ros.String, queue_size=10)
        self.event = rospy.Publisher("~event", ros.String, queue_size=10)
        self.scores = rospy.Publisher("~scores", ros.Float32MultiArray, queue_size=1)
        self.sma = rospy.Publisher("~sma", ros.Float32MultiArray, queue_size=1)
        self.debug = rospy.Publisher("~debug_image", ros.Image, queue_size=1)
        rospy.Service("~start", ros.Trigger, self._trigger(core.start))
        rospy.Service("~stop", ros.Trigger, self._trigger(core.stop))
        rospy.Service("~reload", ros.Trigger, self._trigger(self._reload))
        rospy.Service("~stats", ros.Trigger, self._trigger(core.stats))
        self._subscribe_regions()
        # queue of one + a receive buffer for whole frames: the newest frame wins, no backlog builds up
        rospy.Subscriber(image_topic, message_class, self._on_image, queue_size=1, buff_size=RECEIVE_BUFFER)
        core.started(origin)
        self._diagnostics = ros.diagnostic_updater.Updater()
        self._diagnostics.setHardwareID("none")  # software: no device of its own
        self._diagnostics.add(DIAGNOSTIC_NAME, self._diagnose)
        threading.Thread(target=self._watch, name="cookstate-watch", daemon=True).start()

    def _log(self, level: str, message: str) -> None:
        log = {"info": self.rospy.loginfo, "warn": self.rospy.logwarn, "error": self.rospy.logerr}
        log.get(level, self.rospy.logfatal)(f"cookstate: {message}")

    # -- control -----------------------------------------------------------------------------------
    def _trigger(self, action):
        def handle(_request):
            try:
                message = action()
                return self.ros.TriggerResponse(success=True, message=message)
            except CookstateError as exc:
                self.rospy.logwarn(f"cookstate: {exc}")
                return self.ros.TriggerResponse(success=False, message=str(exc))

        return handle

    def _reload(self) -> str:
        rospy = self.rospy
        try:
            regions = regions_from_param(rospy.get_param("~regions", []))
            recognizers = recognizers_from_param(rospy.get_param("~recognizers", []), regions)
            self.core.reconfigure(recognizers, regions)
        except CookstateError as exc:  # refused: the server shows again what runs, so `rosparam get` tells the truth
            try:
                self._publish_params()
            except Exception as unwritten:  # the master went away: the refusal is still the answer
                raise CookstateError(f"{exc}; the running configuration stays ({unwritten})") from None
            raise CookstateError(f"{exc}; the running configuration stays, and the parameters show it again") from None
        self._subscribe_regions()  # the parameters stay as the robot program wrote them
        rospy.loginfo(f"cookstate: reloaded from the parameter server: {self.core.configuration()}")
        return f"reloaded {len(recognizers)} recognizers on {len(self.monitor.regions)} regions; armed"

    def _publish_params(self) -> None:
        """The configuration the flags gave, so `rosparam get` shows it and a robot program edits it for ~reload."""
        self.rospy.set_param("~regions", regions_param(self.monitor.regions))
        self.rospy.set_param("~recognizers", [recognizer_param(r) for r in self.monitor.recognizers])

    def _subscribe_regions(self) -> None:
        names = {r.name for r in self.monitor.regions}
        for name in set(self._region_subscribers) - names:
            self._region_subscribers.pop(name).unregister()
        for name in names - set(self._region_subscribers):
            self._region_subscribers[name] = self.rospy.Subscriber(
                f"~region/{name}", self.ros.RegionOfInterest, self._on_region, callback_args=name, queue_size=1
            )

    def _on_region(self, roi, name: str) -> None:
        box = Region(name, int(roi.x_offset), int(roi.y_offset), int(roi.width), int(roi.height))
        try:
            if box.w <= 0 or box.h <= 0:
                raise CookstateError(f"region {name!r} re-aimed to an empty box {box.box}")
            self.monitor.reaim(name, box)  # no parameter written: a tracker streams ROIs while a program edits them
            self.core.say("info", f"region {name} re-aimed to {box.box}", throttle="reaimed")
        except CookstateError as exc:
            self.core.say("warn", str(exc), throttle="reaim refused")

    # -- frames ------------------------------------------------------------------------------------
    def _on_image(self, message) -> None:
        self.core.on_image(message, stamp_ns(message.header), self.rospy.Time.now().to_nsec())

    def spin(self) -> None:
        """Main thread: score the newest kept frame, publish; until SIGINT/SIGTERM (rospy's handlers), frames
        that keep failing, or a master that is gone (NodeFailed: exit 1)."""
        self.rospy.loginfo(f"cookstate: waiting for the first frame on {self.image_topic}")
        while not self.rospy.is_shutdown():
            pending = self.core.next_frame()
            if pending is None:
                continue
            ticket, message = pending
            # a region no recogniser watches is encoded only while someone reads its scores
            read = any(p.get_num_connections() > 0 for p in (self.scores, self.sma, self.debug))
            self.core.score(ticket, read, lambda sample: self._publish(sample, ticket.image, message.header))

    # -- health: the master, the pace, /diagnostics ------------------------------------------------
    def _watch(self) -> None:
        """Its own thread: asks the master every MASTER_POLL_S whether it knows this node (roscore gone, or
        restarted and knowing nothing of it: the node is orphaned, its topics, services and parameters gone),
        and ends the node when it does not twice in a row, or does not answer for ~master_timeout; publishes
        /diagnostics and says when the scored rate falls behind, every DIAGNOSTIC_PERIOD_S. A frame thread
        stuck in an encode does not stop it."""
        rospy = self.rospy
        master_uri = _master_uri()
        master = xmlrpc.client.ServerProxy(master_uri, transport=_TimeoutTransport(MASTER_TIMEOUT_S))
        name, uri = rospy.get_name(), rospy.get_node_uri()
        forgot, silent_since = 0, None  # polls in a row that found the node unknown; since when none answered
        next_diagnosis = time.monotonic()
        while not rospy.is_shutdown() and self.core.ending is None:
            asked = time.monotonic()
            problem = None
            try:
                code, _, known = cast(tuple, master.lookupNode(name, name))
                forgot, silent_since = (0 if code == 1 and known == uri else forgot + 1), None
                if forgot >= MASTER_FORGOT_POLLS:
                    problem = "no longer knows this node (roscore restarted?)"
            except (OSError, xmlrpc.client.Error) as exc:
                silent_since = asked if silent_since is None else silent_since
                if asked - silent_since >= self._master_timeout_s:
                    problem = f"does not answer ({exc}) for {self._master_timeout_s:g} s (~master_timeout)"
            if problem is not None:
                self.core.end(
                    f"cookstate ros: the master at {master_uri} {problem}: this node's topics, services and "
                    "parameters are gone with it; ending (exit 1) so that roslaunch's respawn starts it afresh"
                )
                return
            if time.monotonic() >= next_diagnosis:
                next_diagnosis += DIAGNOSTIC_PERIOD_S
                self.core.say_the_pace()
                try:
                    self._diagnostics.force_update()
                except Exception as exc:  # a publisher shut down under it: the next round says it again
                    rospy.logdebug(f"cookstate: /diagnostics not published: {exc}")
            time.sleep(max(0.0, MASTER_POLL_S - (time.monotonic() - asked)))

    def _diagnose(self, stat):
        """/diagnostics (diagnostic_updater's task): NodeCore.diagnose's verdict."""
        level, summary, values = self.core.diagnose()
        stat.summary(getattr(self.ros.DiagnosticStatus, level), summary)
        for key, value in values:
            stat.add(key, value)
        return stat

    def _publish(self, sample: Sample, frame, header) -> None:
        for event in sample.events:
            self.state.publish(self.ros.String(data=event.positive))
            self.event.publish(self.ros.String(data=self.core.event_record(event, sample)))
            self.rospy.loginfo(f"cookstate: {event.positive!r} on {event.region} at t={event.t:.2f} s ({event.prompt})")
        self.scores.publish(self._array(sample.scores.p_pos, sample))
        self.sma.publish(self._array(sample.sma, sample))
        if self.debug.get_num_connections() > 0:
            self.debug.publish(self._debug_image(sample, frame, header))

    def _array(self, values, sample: Sample):
        dimension, array = self.ros.MultiArrayDimension, self.ros.Float32MultiArray()
        array.layout.dim = [
            dimension(label=label, size=size, stride=stride) for label, size, stride in self.core.array_layout(sample)
        ]
        array.data = [float(v) for v in values.ravel()]
        return array

    def _debug_image(self, sample: Sample, frame, header):
        """The drawing, stamped with the input frame's header (stamp and frame_id), as image pipelines expect."""
        image = draw_overlay(frame, sample.drawing)
        height, width = image.shape[:2]
        message = self.ros.Image(height=height, width=width, encoding="bgr8", step=width * 3)
        message.header.stamp = header.stamp
        message.header.frame_id = header.frame_id
        message.data = image.tobytes()
        return message


class _TimeoutTransport(xmlrpc.client.Transport):
    """XML-RPC to the master with a timeout: a master that hangs must not hang the watch."""

    def __init__(self, timeout_s: float):
        super().__init__()
        self.timeout_s = timeout_s

    def make_connection(self, host):
        connection = super().make_connection(host)
        connection.timeout = self.timeout_s
        return connection


def _master_uri() -> str:
    import rosgraph

    return rosgraph.get_master_uri()
