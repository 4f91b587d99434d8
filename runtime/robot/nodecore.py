"""What the ROS 1 and ROS 2 nodes share beyond Monitor: the frame slot, the failure rules, the pace and health
verdicts, the texts a person reads (no ROS here: each adapter passes its own logger and clock).

Frames come on a subscriber thread (`on_image`: the tick rule on the stamp, then the decode; only a frame that
decoded takes the tick, and the newest kept frame waits in a slot of one), and are scored on the node's main
thread (`next_frame`, then `score`). A frame that fails is skipped and logged (throttled); FAILURES_TO_END in a
row end the node with an error (NodeFailed: exit 1), so that a launch system's respawn can act. `diagnose` is
the one verdict behind both nodes' /diagnostics: OK, WARN or ERROR, with the same words and values.
"""

from __future__ import annotations

import threading
import time
from typing import Any, Callable, Sequence

from ..base.errors import CookstateError, NodeFailed, UndecodableImage
from ..base.files import check_known_keys, json_text
from ..frames.rosimage import COMPRESSED_TYPE, RAW_TYPE, to_bgr
from ..frames.ticks import PACE_PERIOD_S, UNDECODABLE_IN_A_ROW, UndecodableFrames, falling_behind
from ..method.recognizer import Recognizer, rate_warning, recognizers_rate
from ..towers.preprocess import Region, RegionOutsideFrame
from ..towers.prompts import PromptPair, prompt_label, shown_prompt
from .monitor import Monitor, Sample, Ticket

FAILURES_TO_END = UNDECODABLE_IN_A_ROW  # frames in a row that fail (not decode failures: those too) end the node
LOG_THROTTLE_S = 10.0  # a message that repeats is logged at most this often
DIAGNOSTIC_PERIOD_S = 1.0  # /diagnostics, and the falling-behind check, once a second
DIAGNOSTIC_NAME = "pace and frames"  # the status is "<node name>: pace and frames", as diagnostic_updater names it
# a recogniser's fields, as the node's parameters hold them (the recogniser file's keys, boxes aside)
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

Log = Callable[[str, str], None]  # (level: "info" | "warn" | "error" | "fatal", message)


def camera_topic(image_topic: str, transport: str) -> tuple[str, str]:
    """(topic, message type) of the camera: `image`, or with the compressed transport `image/compressed`, as
    image_transport names it (so a remap of `image` moves it too). `image_topic`: `image` resolved."""
    if transport == "compressed":
        return f"{image_topic}/compressed", COMPRESSED_TYPE
    return image_topic, RAW_TYPE


def recognizer_from_fields(item: Any, where: str, boxes: dict[str, list[int]]) -> Recognizer:
    """One recogniser from its parameter fields (PARAM_KEYS); its box from the node's regions."""
    if not isinstance(item, dict):
        raise CookstateError(f"{where} must be an object with threshold, region and prompt, got {item!r}")
    check_known_keys(item, where, PARAM_KEYS)
    if "threshold" not in item:
        raise CookstateError(f"{where} needs a threshold")
    region = item.get("region", "full")
    if region not in boxes:
        raise CookstateError(f"{where}: region {region!r} is not among the regions ({', '.join(boxes) or 'none'})")
    try:
        return Recognizer(**{**item, "region": region, "box": boxes[region]})
    except (CookstateError, TypeError) as exc:
        raise CookstateError(f"{where}: {exc}") from None


def recognizer_param(recognizer: Recognizer) -> dict:
    """A recogniser's fields as parameters: those it has (no None), its prompt only where it names no sentences."""
    data = recognizer.to_json()
    return {k: data[k] for k in PARAM_KEYS if data.get(k) is not None and not (k == "prompt" and recognizer.positive)}


class Unreadable(Exception):
    """A frame in an encoding the node cannot read (not a bad frame: every frame of such a topic fails)."""


class NodeCore:
    def __init__(
        self,
        model,
        recognizers: Sequence[Recognizer],
        regions: Sequence[Region],
        prompts: Sequence[str | PromptPair],
        rate_hz: float | None,
        window: int,
        image_topic: str,
        message_type: str,
        log: Log,
        now: Callable[[], float] = time.monotonic,
        command: str = "cookstate ros",
    ):
        """`log` takes what the node says (the adapter prefixes and routes it); `now`: the clock of the node's
        own timers in seconds (monotonic, or ROS 2's sim time), for stall detection. `rate_hz`: None for the
        rate the recognisers were calibrated at (or 10); a recogniser calibrated at another is warned about."""
        self.model = model
        self.prompts = list(prompts)  # scored beside the recognisers' own prompts, published on ~scores
        self.image_topic, self._type, self._log, self.now, self.command = image_topic, message_type, log, now, command
        rate_hz, self.rate_warnings = recognizers_rate(recognizers, rate_hz)
        undecodable = UndecodableFrames(f"topic {image_topic}", warn=lambda m: log("warn", m))
        self.monitor = Monitor(
            model, recognizers, regions, self.prompts, rate_hz=rate_hz, window=window, undecodable=undecodable
        )
        self._sentences: dict[str, str] = {}  # prompt label -> positive sentence, for what a person reads
        self.learn_sentences()
        self._pending: tuple[Ticket, Any] | None = None  # the newest kept frame: (Ticket, message)
        self._wake = threading.Condition()
        self._last_frame: float | None = None  # `now` at the last image message; None before the first
        self._warned_stall = False
        # what was last said about the stamps: clock, zero stamps, restarts
        self._clock_notes: tuple[str | None, bool, int] = (None, False, 0)
        # frames in a row that failed other than by not decoding (those meet the Sampler's policy): any frame
        # tried since that did not fail ends the run, whatever it was (scored, skipped for its box, undecodable)
        self._failing = 0
        self.last_failure: str | None = None  # why the last frame tried failed; None once one did not
        self._failing_lock = threading.Lock()  # frames are decoded on the subscriber thread, scored on the main
        self.ending: str | None = None  # why the node must end (exit 1), said by another thread than spin's
        self._behind_said = False  # the falling-behind warning is out; "back at pace" is due when it ends
        self.encoder = model.encoder_record()  # int8 only where it is accurate on this CPU (imageencoder.py)
        self.unreadable = 0  # frames in an encoding it cannot read (each left its tick to the next frame)
        self.stall_s = max(2.0, 10.0 / self.monitor.rate_hz)
        self._said_at: dict[str, float] = {}  # throttled messages: key -> monotonic time last said

    # -- saying things -----------------------------------------------------------------------------
    def say(self, level: str, message: str, throttle: str | None = None) -> None:
        """Log; with `throttle` (a key), at most once per LOG_THROTTLE_S for that key."""
        if throttle is not None:
            now = time.monotonic()
            if now - self._said_at.get(throttle, -LOG_THROTTLE_S) < LOG_THROTTLE_S:
                return
            self._said_at[throttle] = now
        self._log(level, message)

    def learn_sentences(self) -> None:
        """Each prompt's positive sentence, so logs and labels show `'water boiling'`, not `adhoc:1f2e3d4c`."""
        for prompt in self.monitor.watcher.prompts:
            pair = prompt if isinstance(prompt, PromptPair) else self.model.prompt_sentences(prompt)
            self._sentences[pair.name] = pair.positive

    def shown(self, label: str) -> str:
        return shown_prompt(label, self._sentences.get(label))

    def configuration(self) -> str:
        """What runs, as a person reads it: recognisers, what is scored beside them, regions and boxes."""
        watched = [
            f"{self.shown(r.prompt)}@{r.region} >= {r.threshold:g} (window {r.window})"
            for r in self.monitor.recognizers
        ]
        scored = [self.shown(prompt_label(p)) for p in self.monitor.watcher.prompts]
        regions = [f"{r.name} {list(r.box)}" for r in self.monitor.regions]
        return (
            f"recognizers: {', '.join(watched) or 'none'}; scoring {', '.join(scored)}; regions: {', '.join(regions)}"
        )

    def what_runs(self) -> str:
        """The threads and why, the encoder and why, the regions encoded: the start-up line and ~stats say it."""
        thread = self.model.thread_record()
        encoder = self.encoder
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

    def started(self, origin: str) -> None:
        """The start-up lines: what it listens to, where its configuration came from, what runs."""
        self.say("info", f"{self.image_topic} at {self.monitor.rate_hz:g} Hz; configured from {origin}: "
                 f"{self.configuration()}")  # fmt: skip
        self.say("info", self.what_runs())
        for warning in self.rate_warnings:
            self.say("warn", warning)
        if not self.model.semantic:
            self.say("warn", "the model has random weights: its state messages are not recognition")

    # -- control (the services' answers) -----------------------------------------------------------
    def start(self) -> str:
        self.monitor.arm()
        return "armed: SMAs and detections cleared; t restarts at the next frame"

    def stop(self) -> str:
        self.monitor.pause()
        return "paused: frames are not scored until ~start"

    def reconfigure(self, recognizers: Sequence[Recognizer], regions: Sequence[Region]) -> None:
        """New recognisers and regions (new sentences: the text tower embeds them), armed; on an error
        (CookstateError) the running configuration stays."""
        self.monitor.configure(recognizers, regions, self.prompts)
        self.learn_sentences()
        for recognizer in recognizers:  # the rate is the node's: a reload does not change it
            warning = rate_warning(recognizer, self.monitor.rate_hz, "this node")
            if warning is not None:
                self.say("warn", warning)

    def stats(self) -> str:
        thread = self.model.thread_record()
        stats = self.monitor.stats | {
            "threads": thread["threads"],
            "threads_reason": thread["threads_reason"],
            "thread_switches": thread["thread_switches"],
            "encoder": self.encoder,
            "regions_encoded": self.monitor.regions_encoded,  # at the last frame
            "regions_skipped": [r for r in self.monitor.watcher.unwatched if r not in self.monitor.regions_encoded],
            "unreadable": self.unreadable,
        }
        return json_text(stats, "~stats")

    # -- frames ------------------------------------------------------------------------------------
    def on_image(self, message, stamp: int, received_ns: int) -> None:
        """Subscriber thread: the tick rule on the stamp, then (a frame on a tick) the decode, as the Sampler of
        every source has it: only a frame that decoded takes the tick. The newest kept frame waits."""
        if self._last_frame is None:
            self.say("info", f"first frame on {self.image_topic}")
        self._last_frame = self.now()

        def decode():
            try:
                return to_bgr(self._type, message, self.image_topic)
            except UndecodableImage:
                self._frame_did_not_fail()  # the Sampler's policy counts it, in its own row
                raise
            except CookstateError as exc:  # an encoding it cannot read: every frame of the topic will fail alike
                raise Unreadable(str(exc)) from None

        try:
            ticket = self.monitor.offer(stamp, received_ns, decode)
        except Unreadable as exc:
            self.unreadable += 1  # not a tick: it leaves its tick to the next frame, as a bad frame does
            self._frame_failed(f"skipped the frame stamped {stamp / 1e9:.3f}: {exc}", ticked=False)
            return
        except CookstateError as ending:  # the Sampler's policy: too many in a row did not decode
            self.end(f"{self.command}: {ending}")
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
            self.say("warn", f"{self.image_topic} sends zero header stamps; using arrival times")
        if notes[1] and not said[1]:
            self.say("warn", f"{self.image_topic}: dropping frames with zero stamps on a stamped topic")
        if clock.restarts > said[2]:
            self.say("warn", f"{self.image_topic}: stamps jumped back (a replay?); t restarts at 0")

    def end(self, why: str) -> None:
        """From any thread: the node ends with exit 1 (the main loop raises NodeFailed), so `respawn` can act."""
        with self._wake:
            if self.ending is None:
                self.ending = why
            self._wake.notify()

    def next_frame(self, timeout_s: float = 0.25) -> tuple[Ticket, Any] | None:
        """Main thread: the newest kept frame, or None after `timeout_s` (a stall warned about once); raises
        NodeFailed (logged) when the node must end."""
        with self._wake:
            if self._pending is None and self.ending is None:
                self._wake.wait(timeout=timeout_s)
            pending, self._pending = self._pending, None
            ending = self.ending
        if ending is not None:
            self.say("fatal", ending)
            raise NodeFailed(ending)
        if pending is None:
            if self.monitor.armed and self._stalled() is not None and not self._warned_stall:
                self._warned_stall = True
                self.say("warn", f"frames on {self.image_topic} stopped: none for {self.stall_s:.0f} s")
            return None
        self._warned_stall = False
        return pending

    def _stalled(self) -> float | None:
        """Seconds since the last frame where that is longer than `stall_s`; else None (no frame yet included)."""
        last = self._last_frame
        quiet = None if last is None else self.now() - last
        return quiet if quiet is not None and quiet > self.stall_s else None

    def score(self, ticket: Ticket, read: bool, publish: Callable[[Sample], None]) -> None:
        """Score one kept (decoded) frame and `publish` it; a failure skips it, counted and logged (throttled),
        and FAILURES_TO_END in a row end the node (NodeFailed, logged). `read`: whether someone reads ~scores,
        ~sma or ~debug_image (a region no recogniser watches is encoded only then)."""
        stamp = ticket.stamp_ns / 1e9
        taken = time.monotonic()
        frame = ticket.image
        assert frame is not None, "on_image offers every frame with its decode, so its ticket carries the image"
        try:
            sample = self.monitor.feed(ticket, frame, skip_unwatched=not read)
            if sample is not None:  # None: re-armed or paused since the frame came (counted by the monitor)
                publish(sample)
        except RegionOutsideFrame as exc:  # a box set up for another camera: this frame's, not the node's, fault
            self.monitor.drop("a region lies outside the frame")
            self._frame_did_not_fail()
            self.say("warn", f"skipped frames stamped from {stamp:.3f}: {exc}", throttle="outside")
            return
        except Exception as exc:
            name = "" if isinstance(exc, CookstateError) else f"{type(exc).__name__}: "
            self._frame_failed(f"skipped the frame stamped {stamp:.3f}: {name}{exc}")
            if self.ending is not None:
                self.say("fatal", self.ending)
                raise NodeFailed(self.ending) from None
            return
        self._frame_did_not_fail()
        # with --threads auto: judged on the samples, another count tried in a tick's idle time, switches logged
        self.model.sample_took(time.monotonic() - taken, say=lambda line: self.say("info", line))

    def _frame_failed(self, message: str, ticked: bool = True) -> None:
        if ticked:
            self.monitor.drop("failed")
        with self._failing_lock:
            self._failing += 1
            self.last_failure = message
            failing = self._failing
        self.say("error", message, throttle="failed")
        if failing >= FAILURES_TO_END:
            self.end(f"{self.command}: its last {failing} frames in a row failed; the last: {message}")

    def _frame_did_not_fail(self) -> None:
        with self._failing_lock:
            self._failing = 0
            self.last_failure = None

    # -- what is published -------------------------------------------------------------------------
    @staticmethod
    def event_record(event, sample: Sample) -> str:
        """~event's JSON: the state change, the frame's stamp, the SMA and threshold that fired."""
        record = {
            "t": event.t,
            "stamp": sample.stamp_ns / 1e9,
            "region": event.region,
            "prompt": event.prompt,
            "positive": event.positive,
            "value": event.value,
            "threshold": event.threshold,
        }
        return json_text(record, "the event")

    def array_layout(self, sample: Sample) -> list[tuple[str, int, int]]:
        """~scores' and ~sma's layout, (label, size, stride) per dimension [region, prompt]: stable labels for
        programs, the sentences beside them for people."""
        regions, prompts = list(sample.scores.regions), list(sample.scores.prompts)
        sentences = [self._sentences.get(p) for p in prompts]
        return [
            (json_text({"region": regions}, "the layout"), len(regions), len(regions) * len(prompts)),
            (json_text({"prompt": prompts, "positive": sentences}, "the layout"), len(prompts), len(prompts)),
        ]

    # -- health: the pace, /diagnostics -------------------------------------------------------------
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
            f"; {self.shown(r.prompt)}@{r.region}: {r.window} samples = "
            + ("for ever" if not scored else f"{r.window / scored:.3g} s")
            + (f", calibrated as {r.window / r.rate_hz:.3g} s" if r.rate_hz else "")
            for r in self.monitor.recognizers
        )
        return f"{falling_behind(pace, windows)} ({why})"

    def say_the_pace(self) -> None:
        """Once a DIAGNOSTIC_PERIOD_S: warns (throttled) while behind the pace, says when it is back."""
        pace = self.monitor.pace()
        if self.monitor.armed and pace["behind"]:
            self._behind_said = True
            self.say("warn", self._behind(pace), throttle="behind")
        elif self._behind_said and pace["scored_hz"] is not None:
            self._behind_said = False
            self.say("info", f"back at pace: scored {pace['scored_hz']:.3g} Hz of {pace['rate_hz']:g} Hz")

    def diagnose(self) -> tuple[str, str, list[tuple[str, str]]]:
        """(level, summary, values) of /diagnostics: ERROR when frames fail or stopped coming, WARN when behind
        the pace or no frame came yet, OK otherwise (paused included); the pace, threads, encoder and regions
        beside it. Level: "OK", "WARN" or "ERROR"."""
        pace = self.monitor.pace()
        last, failure, stalled = self._last_frame, self.last_failure, self._stalled()
        if failure is not None:
            level, summary = "ERROR", f"frames fail: {failure}"
        elif stalled is not None:
            level, summary = "ERROR", f"no frame on {self.image_topic} for {stalled:.0f} s"
        elif last is None:
            level, summary = "WARN", f"no frame yet on {self.image_topic}"
        elif not self.monitor.armed:
            level, summary = "OK", "paused (~start arms)"
        elif pace["behind"]:
            level, summary = "WARN", self._behind(pace)
        elif pace["scored_hz"] is None:
            level, summary = "OK", f"armed; the scored rate is known after {PACE_PERIOD_S:g} s of frames"
        else:
            level, summary = "OK", f"at pace: scored {pace['scored_hz']:.3g} Hz of {pace['rate_hz']:g} Hz"
        thread = self.model.thread_record()
        values = [
            ("rate_hz", pace["rate_hz"]),
            ("scored_hz", pace["scored_hz"]),
            ("window_spans_s", pace["window_spans_s"]),
            ("threads", thread["threads"]),
            ("threads_reason", thread["threads_reason"]),
            ("encoder", self.encoder["precision"]),
            ("regions_encoded", ", ".join(self.monitor.regions_encoded)),
            ("image_topic", self.image_topic),
        ]
        return level, summary, [(key, "unknown yet" if value is None else str(value)) for key, value in values]
