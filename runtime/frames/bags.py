"""Rosbags as frame sources: a ROS 1 `.bag`, a ROS 2 bag folder (metadata.yaml + .db3/.mcap), a bare `.mcap`.

Read with the `rosbags` library (the `ros` extra), which needs no ROS installation. A frame's time is its
header stamp minus the first stamp on the topic, in integer nanoseconds before it becomes seconds; the tick
rule is applied to that time before a message is decoded, so frames that are not scored cost no decode.
"""

from __future__ import annotations

import sys
from functools import partial
from pathlib import Path
from typing import Iterator

import numpy as np

from ..base.errors import CookstateError, UndecodableImage
from .framesource import FrameSource, SampledFrame
from .identity import source_identity
from .rosimage import IMAGE_TYPES, normalise_type, stamp_ns, to_bgr
from .ticks import DEFAULT_RATE_HZ, UNDECODABLE_IN_A_ROW, Sampler, StampClock, TickRule, UndecodableFrames

INSTALL_HINT = 'pip install "cookstate[ros]"'
BAG_SUFFIXES = (".bag", ".mcap")  # ROS 1 bags and bare MCAP files; a ROS 2 bag is a folder with metadata.yaml


def is_bag(path: str | Path) -> bool:
    path = Path(path)
    if path.is_dir():
        return (path / "metadata.yaml").is_file()
    return path.suffix.lower() in BAG_SUFFIXES


def _open_reader(path: Path):
    """An open AnyReader, and the standard types of the bag's ROS version: the only ones a ROS 2 bag from
    before Iron (metadata versions 4-7, and any .db3 or .mcap recorded without them) can be read with, as it
    stores no message definitions. Where a bag stores definitions they are used (and checked by hash)."""
    try:
        from rosbags.highlevel import AnyReader
        from rosbags.typesys import Stores, get_typestore
    except ImportError:
        raise CookstateError(f"reading bags needs the rosbags library: {INSTALL_HINT}") from None
    # sensor_msgs' Image and CompressedImage are the same in every ROS 2 distro from Foxy on
    standard = get_typestore(Stores.ROS1_NOETIC if path.suffix == ".bag" else Stores.ROS2_HUMBLE)
    reader = AnyReader([path], default_typestore=standard)
    reader.open()
    return reader, standard


class BagSource(FrameSource):
    """Frames of one image topic of a bag, sampled at `rate_hz` by header stamp."""

    def __init__(self, path: str | Path, topic: str | None = None, rate_hz: float = DEFAULT_RATE_HZ):
        self.source = Path(path)
        self.name = str(self.source)
        self.rate_hz = TickRule(rate_hz).rate_hz
        if not self.source.exists():
            raise CookstateError(f"bag {self.source} does not exist")
        try:
            self._reader, self._standard_types = _open_reader(self.source)
        except CookstateError:
            raise
        except Exception as exc:  # rosbags raises its own, struct's and sqlite's errors for broken files
            hint = ""
            if self.source.suffix.lower() == ".bag":  # a ROS 1 bag cut short has lost its index at the end
                hint = f" (if the recording was cut short, `rosbag reindex {self.source}` recovers its messages)"
            raise CookstateError(f"cannot open bag {self.source}: {exc}{hint}") from None
        try:
            self._choose_topic(topic)
            self._peek()
        except BaseException:
            self.close()
            raise
        self.frames_read = 0
        self.last_place = (0, 0)  # (receive time in ns, rank among messages of that time) of the last frame yielded
        self._sampler = self._new_sampler()

    # -- topics ------------------------------------------------------------------------------------
    def image_topics(self) -> dict[str, tuple[str, int]]:
        """{topic: (message type, message count)} of the bag's image topics."""
        return {
            name: (normalise_type(info.msgtype), info.msgcount)
            for name, info in sorted(self._reader.topics.items())
            if info.msgtype and normalise_type(info.msgtype) in IMAGE_TYPES
        }

    def _topic_list(self) -> str:
        topics = self.image_topics()
        if not topics:
            others = ", ".join(f"{n} ({i.msgtype})" for n, i in sorted(self._reader.topics.items())) or "none"
            return f"it has no image topics ({' or '.join(IMAGE_TYPES)}); its topics: {others}"
        listed = "; ".join(f"{name} ({msgtype}, {count} messages)" for name, (msgtype, count) in topics.items())
        return f"its image topics: {listed}"

    def _choose_topic(self, topic: str | None) -> None:
        topics = self.image_topics()
        if topic is None:
            if len(topics) != 1:
                raise CookstateError(f"bag {self.source} needs --topic NAME; {self._topic_list()}")
            topic = next(iter(topics))
        elif topic not in topics:
            raise CookstateError(f"bag {self.source} has no image topic {topic}; {self._topic_list()}")
        self.topic = topic
        self.message_type = topics[topic][0]
        self.message_count = topics[topic][1]
        self._connections = [c for c in self._reader.connections if c.topic == topic]
        # a bag that stores definitions of some types but not of this one: the standard type reads it
        known = self._reader.typestore.fielddefs
        self._deserialize = self._reader.deserialize
        if any(c.msgtype not in known for c in self._connections):
            standard = self._standard_types
            self._deserialize = standard.deserialize_cdr if self._reader.is2 else standard.deserialize_ros1

    def _raw_messages(self) -> Iterator[tuple[object, int, bytes]]:
        """(connection, receive time in ns, serialized message) of the topic, in the bag's order."""
        return self._reader.messages(connections=self._connections)

    def _deserialized(self, connection, raw: bytes):
        try:
            return self._deserialize(raw, connection.msgtype)
        except Exception as exc:  # rosbags' and struct's errors for a message cut short or garbled
            raise UndecodableImage(f"the message does not deserialize as {connection.msgtype} ({exc})") from None

    def _peek(self) -> None:
        """The first message fixes the clock (stamps or receive time) and the start; the first that decodes
        as an image, the frame size. An encoding cookstate cannot read refuses the bag; messages that do not
        decode are passed over, as in a run, until UNDECODABLE_IN_A_ROW of them say the topic is garbage."""
        messages = self._raw_messages()
        first = None
        reason = ""
        for number in range(UNDECODABLE_IN_A_ROW):
            try:
                connection, receive_ns, raw = next(messages)
            except StopIteration:
                if number == 0:
                    raise CookstateError(f"bag {self.source}: topic {self.topic} has no messages") from None
                raise CookstateError(
                    f"bag {self.source}, topic {self.topic}: none of its {number} messages decodes ({reason})"
                ) from None
            except Exception as exc:
                raise CookstateError(f"cannot read bag {self.source}, topic {self.topic}: {exc}") from None
            try:
                message = self._deserialized(connection, raw)
                if first is None:
                    first = (stamp_ns(message.header), receive_ns)
                image = to_bgr(self.message_type, message, self.topic)  # refuses an encoding it cannot read
                break
            except UndecodableImage as exc:
                reason = str(exc)
        else:
            raise CookstateError(
                f"bag {self.source}, topic {self.topic}: its first {UNDECODABLE_IN_A_ROW} messages cannot be "
                f"decoded (the last: {reason})"
            )
        self.height, self.width = image.shape[:2]
        header_ns, receive_ns = first
        self.clock = "header.stamp" if header_ns != 0 else "receive time"
        self.first_stamp_ns = header_ns if header_ns != 0 else receive_ns

    def describe(self) -> dict:
        """What run.json records so that an event maps back to robot time (expected_samples: None, as stamps,
        not a frame rate, decide)."""
        return {
            **super().describe(),
            "bag": self.name,
            "topic": self.topic,
            "message_type": self.message_type,
            "clock": self.clock,
            "first_stamp_ns": self.first_stamp_ns,
            "first_stamp": self.first_stamp_ns / 1e9,
            "source_file": source_identity(self.name),  # what a stored run's cache is keyed by
        }

    def stats(self) -> dict:
        dropped = self._dropped()
        undecodable = self._sampler.undecodable.count
        return {**({"dropped": dropped} if dropped else {}), **({"undecodable": undecodable} if undecodable else {})}

    def _new_sampler(self) -> Sampler:
        """The tick rule on header stamps and the bad-frame policy for one pass over the topic."""
        self._stamps = StampClock(self.rate_hz)
        return Sampler(self._stamps, UndecodableFrames(f"bag {self.source}, topic {self.topic}"))

    def _dropped(self) -> dict[str, int]:
        counts = {"zero_stamps": self._stamps.zero_stamps, "backwards": self._stamps.backwards}
        return {what: count for what, count in counts.items() if count}

    def _image(self, message, index: int, t: float) -> np.ndarray:
        """The message's image; an encoding cookstate cannot read ends the run, naming the message."""
        try:
            return to_bgr(self.message_type, message, self.topic)
        except UndecodableImage:  # one bad frame: the bad-frame policy's
            raise
        except CookstateError as exc:
            raise CookstateError(f"bag {self.source}, message {index} (t={t:.3f} s): {exc}") from None

    # -- frames ------------------------------------------------------------------------------------
    def frames(self, until: float | None = None) -> Iterator[SampledFrame]:
        """The sampled frames (a bag does not wait: `until` does not apply)."""
        if self.clock == "receive time":
            print(
                f"cookstate: warning: bag {self.source}, topic {self.topic}: header stamps are zero; "
                "using the bag's receive times",
                file=sys.stderr,
            )
        sampler = self._sampler = self._new_sampler()
        index = -1
        messages = self._raw_messages()
        last_receive_ns, rank = None, 0
        try:
            while True:
                try:
                    connection, receive_ns, raw = next(messages)
                except StopIteration:
                    break
                except Exception as exc:  # a truncated or corrupt bag: what was read so far stays valid
                    raise CookstateError(
                        f"bag {self.source} is damaged after {self.frames_read} messages on {self.topic}: {exc}"
                    ) from None
                index += 1
                self.frames_read = index + 1
                rank = rank + 1 if receive_ns == last_receive_ns else 0  # messages of one receive time, in order
                last_receive_ns = receive_ns
                try:
                    message = self._deserialized(connection, raw)
                except UndecodableImage as exc:  # it has no stamp to be placed by, and is a bad frame all the same
                    sampler.undecodable.skip(str(index), str(exc))
                    continue
                t = self._stamps.time_of(stamp_ns(message.header), receive_ns)
                if t is None:
                    continue
                image = sampler.sample(t, str(index), partial(self._image, message, index, t))
                if image is not None:
                    self.last_place = (receive_ns, rank)  # where image_of finds this frame again
                    yield SampledFrame(t=round(t, 6), index=index, image=image)
        finally:
            dropped = self._dropped()
            if dropped:
                said = {"zero_stamps": "with a zero header stamp", "backwards": "stamped before the frame kept last"}
                print(
                    f"cookstate: warning: bag {self.source}, topic {self.topic}: dropped messages: "
                    + ", ".join(f"{count} {said[what]}" for what, count in dropped.items()),
                    file=sys.stderr,
                )

    def image_of(self, index: int, t: float, place: tuple[int, int]) -> np.ndarray | None:
        """The image of the frame (message `index`, at `t`) frames() yielded at `place` (last_place then): one
        message read, by its receive time, deserialized and decoded; None where the bag holds no such message."""
        receive_ns, rank = place
        messages = self._reader.messages(connections=self._connections, start=receive_ns, stop=receive_ns + 1)
        for number, (connection, _, raw) in enumerate(messages):
            if number == rank:
                return self._image(self._deserialized(connection, raw), index, t)
        return None

    def close(self) -> None:
        reader = getattr(self, "_reader", None)
        if reader is not None:
            try:
                reader.close()
            except Exception:  # closing a damaged bag must not hide the error that ended the run
                pass

    def __enter__(self) -> "BagSource":
        return self

    def __exit__(self, *exc) -> None:
        self.close()
