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
the node with an error (exit 1), and so does a master that is gone (roscore ended, or restarted and no longer
knows the node), within MASTER_GONE_AFTER_S plus a poll, so roslaunch's `respawn` can act.
"""

from __future__ import annotations

import json
import signal
import threading
import time
import xmlrpc.client
from types import SimpleNamespace
from typing import Any, Sequence, cast

from ..base.errors import CookstateError, NodeFailed
from ..base.files import check_known_keys, json_text
from ..frames.rosimage import COMPRESSED_TYPE, RAW_TYPE, UndecodableImage, stamp_ns, to_bgr
from ..frames.ticks import PACE_PERIOD_S, UNDECODABLE_IN_A_ROW, UndecodableFrames, falling_behind
from ..method.recognizer import Recognizer, rate_warning, recognizers_rate
from ..towers.preprocess import Region, RegionOutsideFrame
from ..towers.prompts import PromptPair, prompt_label, shown_prompt
from ..view.debugview import draw_overlay
from .monitor import Monitor, Sample, Ticket

ROS_PACKAGES = (
    "python3-rospy python3-sensor-msgs python3-std-msgs python3-std-srvs python3-roslaunch "
    "python3-rostopic python3-rosservice python3-diagnostic-updater python3-diagnostic-msgs"
)
RECEIVE_BUFFER = 2 * 1920 * 1080 * 4  # two 1080p BGRA frames: rospy's default (64 KiB) makes a backlog
FAILURES_TO_END = UNDECODABLE_IN_A_ROW  # frames in a row that fail (not decode failures: those too) end the node
LOG_THROTTLE_S = 10.0  # a message that repeats is logged at most this often
MASTER_POLL_S = 0.5  # how often the node asks the master whether it still knows the node
MASTER_TIMEOUT_S = 1.0  # a master that takes longer to answer does not answer
MASTER_GONE_AFTER_S = 1.5  # the master unreachable or not knowing the node this long: the node ends (exit 1)
DIAGNOSTIC_PERIOD_S = 1.0  # /diagnostics, and the falling-behind check, once a second
PARAM_KEYS = (
    "prompt",
    "positive",
    "negative",
    "threshold",
    "region",
    "window",
    "discrete",
    "ignore_first",
    "full_window",
    "model",
    "rate_hz",
    "ensemble",
)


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
    recognizers = []
    for number, item in enumerate(value):
        where = f"~recognizers[{number}]"
        if not isinstance(item, dict):
            raise CookstateError(f"{where} must be an object with threshold, region and prompt, got {item!r}")
        check_known_keys(item, where, PARAM_KEYS)
        if "threshold" not in item:
            raise CookstateError(f"{where} needs a threshold")
        region = item.get("region", "full")
        if region not in boxes:
            raise CookstateError(f"{where}: region {region!r} is not in ~regions ({', '.join(boxes) or 'none'})")
        try:
            recognizers.append(Recognizer(**{**item, "region": region, "box": boxes[region]}))
        except (CookstateError, TypeError) as exc:
            raise CookstateError(f"{where}: {exc}") from None
    return recognizers


def recognizer_param(recognizer: Recognizer) -> dict:
    data = recognizer.to_json()
    return {k: data[k] for k in PARAM_KEYS if data.get(k) is not None and not (k == "prompt" and recognizer.positive)}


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
        self.prompts = list(prompts)  # scored beside the recognisers' own prompts, published on ~scores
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
        rate_hz, rate_warnings = recognizers_rate(recognizers, rate_hz)
        image_topic = rospy.resolve_name("image")
        if transport == "compressed":
            image_topic, message_class, self._type = f"{image_topic}/compressed", ros.CompressedImage, COMPRESSED_TYPE
        else:
            message_class, self._type = ros.Image, RAW_TYPE
        self.image_topic = image_topic
        undecodable = UndecodableFrames(f"topic {image_topic}", warn=lambda m: rospy.logwarn(f"cookstate: {m}"))
        self.monitor = Monitor(
            model, recognizers, regions, self.prompts, rate_hz=rate_hz, window=window, undecodable=undecodable
        )
        self._sentences: dict[str, str] = {}  # prompt label -> positive sentence, for what a person reads
        self._learn_sentences()
        if not from_params:  # configured by flags: `rosparam get` shows it and a robot program edits it
            self._publish_params()
        self._pending: tuple[Ticket, Any] | None = None  # the newest kept frame: (Ticket, message)
        self._wake = threading.Condition()
        self._last_frame: float | None = None  # monotonic time of the last image message; None before the first
        self._warned_stall = False
        # what was last said about the stamps: clock, zero stamps, restarts
        self._clock_notes: tuple[str | None, bool, int] = (None, False, 0)
        self._region_subscribers: dict[str, Any] = {}
        # frames in a row that failed other than by not decoding (those meet the Sampler's policy): any frame
        # tried since that did not fail ends the run, whatever it was (scored, skipped for its box, undecodable)
        self._failing = 0
        self._last_failure: str | None = None  # why the last frame tried failed; None once one did not
        self._failing_lock = threading.Lock()  # frames are decoded on the subscriber thread, scored on the main
        self._ending: str | None = None  # why the node must end (exit 1), said by another thread than spin's
        self._behind_said = False  # the falling-behind warning is out; "back at pace" is due when it ends
        self._encoder = model.encoder_record()  # int8 only where it is accurate on this CPU (imageencoder.py)
        self._unreadable = 0  # frames in an encoding it cannot read (each left its tick to the next frame)

        self.state = rospy.Publisher("state", ros.String, queue_size=10)
        self.event = rospy.Publisher("~event", ros.String, queue_size=10)
        self.scores = rospy.Publisher("~scores", ros.Float32MultiArray, queue_size=1)
        self.sma = rospy.Publisher("~sma", ros.Float32MultiArray, queue_size=1)
        self.debug = rospy.Publisher("~debug_image", ros.Image, queue_size=1)
        rospy.Service("~start", ros.Trigger, self._trigger(self._start))
        rospy.Service("~stop", ros.Trigger, self._trigger(self._stop))
        rospy.Service("~reload", ros.Trigger, self._trigger(self._reload))
        rospy.Service("~stats", ros.Trigger, self._trigger(self._stats))
        self._subscribe_regions()
        # queue of one + a receive buffer for whole frames: the newest frame wins, no backlog builds up
        rospy.Subscriber(image_topic, message_class, self._on_image, queue_size=1, buff_size=RECEIVE_BUFFER)
        rospy.loginfo(f"cookstate: {image_topic} at {rate_hz:g} Hz; configured from {origin}: {self._configuration()}")
        rospy.loginfo(f"cookstate: {self._what_runs()}")
        for warning in rate_warnings:
            rospy.logwarn(f"cookstate: {warning}")
        if not model.semantic:
            rospy.logwarn("cookstate: the model has random weights: its state messages are not recognition")
        self._stall_s = max(2.0, 10.0 / self.monitor.rate_hz)
        self._diagnostics = ros.diagnostic_updater.Updater()
        self._diagnostics.setHardwareID("none")  # software: no device of its own
        self._diagnostics.add("pace and frames", self._diagnose)
        threading.Thread(target=self._watch, name="cookstate-watch", daemon=True).start()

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

    def _start(self) -> str:
        self.monitor.arm()
        return "armed: SMAs and detections cleared; t restarts at the next frame"

    def _stop(self) -> str:
        self.monitor.pause()
        return "paused: frames are not scored until ~start"

    def _reload(self) -> str:
        rospy = self.rospy
        try:
            regions = regions_from_param(rospy.get_param("~regions", []))
            recognizers = recognizers_from_param(rospy.get_param("~recognizers", []), regions)
            self.monitor.configure(recognizers, regions, self.prompts)  # new sentences: the text tower embeds them
        except CookstateError as exc:  # refused: the server shows again what runs, so `rosparam get` tells the truth
            try:
                self._publish_params()
            except Exception as unwritten:  # the master went away: the refusal is still the answer
                raise CookstateError(f"{exc}; the running configuration stays ({unwritten})") from None
            raise CookstateError(f"{exc}; the running configuration stays, and the parameters show it again") from None
        self._learn_sentences()
        self._subscribe_regions()  # the parameters stay as the robot program wrote them
        for recognizer in recognizers:  # the rate is the node's: a reload does not change it
            warning = rate_warning(recognizer, self.monitor.rate_hz, "this node")
            if warning is not None:
                rospy.logwarn(f"cookstate: {warning}")
        rospy.loginfo(f"cookstate: reloaded from the parameter server: {self._configuration()}")
        return f"reloaded {len(recognizers)} recognizers on {len(self.monitor.regions)} regions; armed"

    def _learn_sentences(self) -> None:
        """Each prompt's positive sentence, so logs and labels show `'water boiling'`, not `adhoc:1f2e3d4c`."""
        for prompt in self.monitor.watcher.prompts:
            pair = prompt if isinstance(prompt, PromptPair) else self.model.prompt_sentences(prompt)
            self._sentences[pair.name] = pair.positive

    def _shown(self, label: str) -> str:
        return shown_prompt(label, self._sentences.get(label))

    def _configuration(self) -> str:
        """What runs, as a person reads it: recognisers, what is scored beside them, regions and boxes."""
        watched = [
            f"{self._shown(r.prompt)}@{r.region} >= {r.threshold:g} (window {r.window})"
            for r in self.monitor.recognizers
        ]
        scored = [self._shown(prompt_label(p)) for p in self.monitor.watcher.prompts]
        regions = [f"{r.name} {list(r.box)}" for r in self.monitor.regions]
        return (
            f"recognizers: {', '.join(watched) or 'none'}; scoring {', '.join(scored)}; regions: {', '.join(regions)}"
        )

    def _what_runs(self) -> str:
        """The threads and why, the encoder and why, the regions encoded: the start-up line and ~stats say it."""
        thread = self.model.thread_record()
        encoder = self._encoder
        why = f" ({encoder['reason']})" if encoder.get("reason") else ""
        plural = "" if thread["threads"] == 1 else "s"
        return (
            f"image encoder {encoder['precision']}{why}, {thread['threads']} thread{plural} "
            f"({thread['threads_reason']}); "
            f"regions encoded: {self._regions_encoded()}"
        )

    def _regions_encoded(self) -> str:
        """What each frame encodes: the watched regions, the others only while ~scores, ~sma or ~debug_image
        has a subscriber."""
        unwatched = self.monitor.watcher.unwatched
        watched = [r.name for r in self.monitor.regions if r.name not in unwatched]
        if not unwatched:
            return ", ".join(watched)
        return f"{', '.join(watched)}; {', '.join(unwatched)} only while ~scores, ~sma or ~debug_image is subscribed"

    def _stats(self) -> str:
        thread = self.model.thread_record()
        stats = self.monitor.stats | {
            "threads": thread["threads"],
            "threads_reason": thread["threads_reason"],
            "thread_switches": thread["thread_switches"],
            "encoder": self._encoder,
            "regions_encoded": self.monitor.regions_encoded,  # at the last frame
            "regions_skipped": [r for r in self.monitor.watcher.unwatched if r not in self.monitor.regions_encoded],
            "unreadable": self._unreadable,
        }
        return json_text(stats, "~stats")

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
            self.rospy.loginfo_throttle(LOG_THROTTLE_S, f"cookstate: region {name} re-aimed to {box.box}")
        except CookstateError as exc:
            self.rospy.logwarn_throttle(LOG_THROTTLE_S, f"cookstate: {exc}")

    # -- frames ------------------------------------------------------------------------------------
    def _on_image(self, message) -> None:
        """Subscriber thread: the tick rule on the stamp, then (a frame on a tick) the decode, as the Sampler of
        every source has it: only a frame that decoded takes the tick. The newest kept frame waits."""
        if self._last_frame is None:
            self.rospy.loginfo(f"cookstate: first frame on {self.image_topic}")
        self._last_frame = time.monotonic()
        stamp = stamp_ns(message.header)

        def decode():
            try:
                return to_bgr(self._type, message, self.image_topic)
            except UndecodableImage:
                self._frame_did_not_fail()  # the Sampler's policy counts it, in its own row
                raise
            except CookstateError as exc:  # an encoding it cannot read: every frame of the topic will fail alike
                raise _Unreadable(str(exc)) from None

        try:
            ticket = self.monitor.offer(stamp, self.rospy.Time.now().to_nsec(), decode)
        except _Unreadable as exc:
            self._unreadable += 1  # not a tick: it leaves its tick to the next frame, as a bad frame does
            self._frame_failed(f"skipped the frame stamped {stamp / 1e9:.3f}: {exc}", ticked=False)
            return
        except CookstateError as ending:  # the Sampler's policy: too many in a row did not decode
            self._end(f"cookstate ros: {ending}")
            return
        finally:
            self._say_what_the_clock_did()
        if ticket is None:
            return
        with self._wake:
            if self._pending is not None:
                self.monitor.drop("overwritten by a newer frame before it was scored")
            self._pending = (ticket, message)
            self._wake.notify()

    def _say_what_the_clock_did(self) -> None:
        clock = self.monitor.clock
        notes = (clock.clock, clock.zero_stamps > 0, clock.restarts)
        if notes == self._clock_notes:
            return
        said, self._clock_notes = self._clock_notes, notes
        if clock.clock == "receive time" and said[0] != "receive time":
            self.rospy.logwarn(f"cookstate: {self.image_topic} sends zero header stamps; using arrival times")
        if notes[1] and not said[1]:
            self.rospy.logwarn(f"cookstate: {self.image_topic}: dropping frames with zero stamps on a stamped topic")
        if clock.restarts > said[2]:
            self.rospy.logwarn(f"cookstate: {self.image_topic}: stamps jumped back (a replay?); t restarts at 0")

    def _end(self, why: str) -> None:
        """From any thread: the node ends with exit 1 (spin raises NodeFailed), so `respawn` can act."""
        with self._wake:
            if self._ending is None:
                self._ending = why
            self._wake.notify()

    def spin(self) -> None:
        """Main thread: score the newest kept frame, publish; until SIGINT/SIGTERM (rospy's handlers), frames
        that keep failing, or a master that is gone (NodeFailed: exit 1)."""
        rospy = self.rospy
        rospy.loginfo(f"cookstate: waiting for the first frame on {self.image_topic}")
        while not rospy.is_shutdown():
            with self._wake:
                if self._pending is None and self._ending is None:
                    self._wake.wait(timeout=0.25)
                pending, self._pending = self._pending, None
                ending = self._ending
            if ending is not None:
                rospy.logfatal(ending)
                raise NodeFailed(ending)
            if pending is None:
                last = self._last_frame  # None: no frame yet, which the start-up line has said
                stalled = last is not None and time.monotonic() - last > self._stall_s
                if self.monitor.armed and stalled and not self._warned_stall:
                    self._warned_stall = True
                    rospy.logwarn(f"cookstate: frames on {self.image_topic} stopped: none for {self._stall_s:.0f} s")
                continue
            self._warned_stall = False
            try:
                self._score(*pending)
            except NodeFailed as exc:
                rospy.logfatal(str(exc))
                raise

    def _score(self, ticket, message) -> None:
        """Score and publish one kept (decoded) frame; a failure skips it, counted and logged (throttled), and
        FAILURES_TO_END in a row end the node."""
        stamp = ticket.stamp_ns / 1e9
        taken = time.monotonic()
        frame = ticket.image
        try:
            # a region no recogniser watches is encoded only while someone reads its scores
            read = any(p.get_num_connections() > 0 for p in (self.scores, self.sma, self.debug))
            sample = self.monitor.feed(ticket, frame, skip_unwatched=not read)
            if sample is not None:  # None: re-armed or paused since the frame came (counted by the monitor)
                self._publish(sample, frame, message.header)
        except RegionOutsideFrame as exc:  # a box set up for another camera: this frame's, not the node's, fault
            self.monitor.drop("a region lies outside the frame")
            self._frame_did_not_fail()
            self.rospy.logwarn_throttle(LOG_THROTTLE_S, f"cookstate: skipped frames stamped from {stamp:.3f}: {exc}")
            return
        except Exception as exc:
            name = "" if isinstance(exc, CookstateError) else f"{type(exc).__name__}: "
            self._frame_failed(f"skipped the frame stamped {stamp:.3f}: {name}{exc}")
            if self._ending is not None:
                raise NodeFailed(self._ending) from None
            return
        self._frame_did_not_fail()
        # with --threads auto: judged on the samples, another count tried in a tick's idle time, switches logged
        self.model.sample_took(time.monotonic() - taken, say=lambda line: self.rospy.loginfo(f"cookstate: {line}"))

    def _frame_failed(self, message: str, ticked: bool = True) -> None:
        if ticked:
            self.monitor.drop("failed")
        with self._failing_lock:
            self._failing += 1
            self._last_failure = message
            failing = self._failing
        self.rospy.logerr_throttle(LOG_THROTTLE_S, f"cookstate: {message}")
        if failing >= FAILURES_TO_END:
            self._end(f"cookstate ros: its last {failing} frames in a row failed; the last: {message}")

    def _frame_did_not_fail(self) -> None:
        with self._failing_lock:
            self._failing = 0
            self._last_failure = None

    # -- health: the master, the pace, /diagnostics ------------------------------------------------
    def _watch(self) -> None:
        """Its own thread: asks the master every MASTER_POLL_S whether it knows this node (roscore gone, or
        restarted and knowing nothing of it: the node is orphaned, its topics, services and parameters gone),
        and ends the node when not for MASTER_GONE_AFTER_S; publishes /diagnostics and says when the scored
        rate falls behind, every DIAGNOSTIC_PERIOD_S. A frame thread stuck in an encode does not stop it."""
        rospy = self.rospy
        master_uri = _master_uri()
        master = xmlrpc.client.ServerProxy(master_uri, transport=_TimeoutTransport(MASTER_TIMEOUT_S))
        name, uri = rospy.get_name(), rospy.get_node_uri()
        failing_since: float | None = None
        next_diagnosis = time.monotonic()
        while not rospy.is_shutdown() and self._ending is None:
            asked = time.monotonic()
            try:
                code, _, known = cast(tuple, master.lookupNode(name, name))
                problem = None if code == 1 and known == uri else "no longer knows this node (roscore restarted?)"
            except (OSError, xmlrpc.client.Error) as exc:
                problem = f"does not answer ({exc})"
            if problem is None:
                failing_since = None
            else:
                failing_since = asked if failing_since is None else failing_since
                if time.monotonic() - failing_since >= MASTER_GONE_AFTER_S:
                    self._end(
                        f"cookstate ros: the master at {master_uri} {problem}: this node's topics, services and "
                        "parameters are gone with it; ending (exit 1) so that roslaunch's respawn starts it afresh"
                    )
                    return
            if time.monotonic() >= next_diagnosis:
                next_diagnosis += DIAGNOSTIC_PERIOD_S
                self._say_the_pace()
                try:
                    self._diagnostics.force_update()
                except Exception as exc:  # a publisher shut down under it: the next round says it again
                    rospy.logdebug(f"cookstate: /diagnostics not published: {exc}")
            time.sleep(max(0.0, MASTER_POLL_S - (time.monotonic() - asked)))

    def _behind(self, pace: dict) -> str:
        """The falling-behind message of a pace record (Monitor.pace) that is behind: why, and what each
        recogniser's window then spans."""
        if pace["ticks_hz"] >= 0.8 * pace["rate_hz"]:
            why = "the node scores slower than the frames come: ~stats counts those overwritten by a newer frame"
        else:
            why = (
                f"frames took ticks at only {pace['ticks_hz']:.3g} Hz: they come slower than the rate, or the node "
                "is too busy to take them"
            )
        scored = pace["scored_hz"]
        windows = "".join(
            f"; {self._shown(r.prompt)}@{r.region}: {r.window} samples = "
            + ("for ever" if not scored else f"{r.window / scored:.3g} s")
            + (f", calibrated as {r.window / r.rate_hz:.3g} s" if r.rate_hz else "")
            for r in self.monitor.recognizers
        )
        return f"{falling_behind(pace, windows)} ({why})"

    def _say_the_pace(self) -> None:
        pace = self.monitor.pace()
        if self.monitor.armed and pace["behind"]:
            self._behind_said = True
            self.rospy.logwarn_throttle(LOG_THROTTLE_S, f"cookstate: {self._behind(pace)}")
        elif self._behind_said and pace["scored_hz"] is not None:
            self._behind_said = False
            self.rospy.loginfo(f"cookstate: back at pace: scored {pace['scored_hz']:.3g} Hz of {pace['rate_hz']:g} Hz")

    def _diagnose(self, stat):
        """/diagnostics: ERROR when frames fail or stopped coming, WARN when behind the pace or no frame came
        yet, OK otherwise (paused included); the pace, threads, encoder and regions beside it."""
        status, pace = self.ros.DiagnosticStatus, self.monitor.pace()
        last, failure = self._last_frame, self._last_failure
        if failure is not None:
            stat.summary(status.ERROR, f"frames fail: {failure}")
        elif last is not None and time.monotonic() - last > self._stall_s:
            stat.summary(status.ERROR, f"no frame on {self.image_topic} for {time.monotonic() - last:.0f} s")
        elif last is None:
            stat.summary(status.WARN, f"no frame yet on {self.image_topic}")
        elif not self.monitor.armed:
            stat.summary(status.OK, "paused (~start arms)")
        elif pace["behind"]:
            stat.summary(status.WARN, self._behind(pace))
        elif pace["scored_hz"] is None:
            stat.summary(status.OK, f"armed; the scored rate is known after {PACE_PERIOD_S:g} s of frames")
        else:
            stat.summary(status.OK, f"at pace: scored {pace['scored_hz']:.3g} Hz of {pace['rate_hz']:g} Hz")
        thread = self.model.thread_record()
        for key, value in (
            ("rate_hz", pace["rate_hz"]),
            ("scored_hz", pace["scored_hz"]),
            ("window_spans_s", pace["window_spans_s"]),
            ("threads", thread["threads"]),
            ("threads_reason", thread["threads_reason"]),
            ("encoder", self._encoder["precision"]),
            ("regions_encoded", ", ".join(self.monitor.regions_encoded)),
            ("image_topic", self.image_topic),
        ):
            stat.add(key, "unknown yet" if value is None else str(value))
        return stat

    def _publish(self, sample: Sample, frame, header) -> None:
        for event in sample.events:
            positive = event.positive
            self.state.publish(self.ros.String(data=positive))
            record = {
                "t": event.t,
                "stamp": sample.stamp_ns / 1e9,
                "region": event.region,
                "prompt": event.prompt,
                "positive": positive,
                "value": event.value,
                "threshold": event.threshold,
            }
            self.event.publish(self.ros.String(data=json_text(record, "the event")))
            self.rospy.loginfo(f"cookstate: {positive!r} on {event.region} at t={event.t:.2f} s ({event.prompt})")
        self.scores.publish(self._array(sample.scores.p_pos, sample))
        self.sma.publish(self._array(sample.sma, sample))
        if self.debug.get_num_connections() > 0:
            self.debug.publish(self._debug_image(sample, frame, header))

    def _array(self, values, sample: Sample):
        dimension, array = self.ros.MultiArrayDimension, self.ros.Float32MultiArray()
        regions, prompts = list(sample.scores.regions), list(sample.scores.prompts)
        array.layout.dim = [
            dimension(label=json.dumps({"region": regions}), size=len(regions), stride=len(regions) * len(prompts)),
            dimension(  # stable labels for programs, the sentences beside them for people
                label=json.dumps({"prompt": prompts, "positive": [self._sentences.get(p) for p in prompts]}),
                size=len(prompts),
                stride=len(prompts),
            ),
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


class _Unreadable(Exception):
    """A frame in an encoding the node cannot read (not a bad frame: every frame of such a topic fails)."""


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
