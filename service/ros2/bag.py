"""Read a robot's bag: rosbag2 (sqlite3 ``.db3``, ``.mcap``; a folder or one file) or ROS 1.

:class:`Bag` wraps ``rosbags.highlevel.AnyReader``: it opens the bag, picks
the sensor topics by message type (:meth:`Bag.choose`), and yields the
chosen topics' messages in log-time order, deserialised (:meth:`Bag.events`).
Every rosbags, sqlite3 or decompression error becomes a
:class:`~service.ros2.errors.BagError` naming the file and what was wrong;
one message that fails to deserialise is counted and skipped, while a bag
that breaks mid-way (truncated, corrupt chunk) stops the iteration with a
BagError, after everything before it was delivered.

Topic choice (each overridable): the first ``PointCloud2`` is the LiDAR; an
``Image`` topic whose first message is a depth encoding (16UC1, mono16,
32FC1) is depth, one with a colour encoding (rgb8, bgr8, ...) colour; a
``CompressedImage`` is colour (or depth for image_transport's
``compressedDepth``); the ``CameraInfo`` beside the colour topic (same
namespace), else the first. Every ``TFMessage`` topic is read: names
ending in ``tf_static`` as static transforms.
"""

from __future__ import annotations

import logging
import sqlite3
import struct
import time
from collections.abc import Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Final, Literal

from service.ros2.cdr_cloud import pointcloud2_from_cdr
from service.ros2.convert import COLOR_ENCODINGS, DEPTH_ENCODINGS, is_depth_format
from service.ros2.errors import BagError, ConversionError
from service.ros2.mcap_views import view_messages

__all__ = [
    "CAMERA_INFO",
    "COMPRESSED_IMAGE",
    "IMAGE",
    "POINTCLOUD2",
    "TF_MESSAGE",
    "Bag",
    "BagEvent",
    "EventKind",
    "TopicChoice",
]

log = logging.getLogger(__name__)

POINTCLOUD2: Final = "sensor_msgs/msg/PointCloud2"
IMAGE: Final = "sensor_msgs/msg/Image"
COMPRESSED_IMAGE: Final = "sensor_msgs/msg/CompressedImage"
CAMERA_INFO: Final = "sensor_msgs/msg/CameraInfo"
TF_MESSAGE: Final = "tf2_msgs/msg/TFMessage"
_TF_TYPES: Final = frozenset({TF_MESSAGE, "tf/msg/tfMessage"})
ODOMETRY: Final = "nav_msgs/msg/Odometry"
_TWIST_TYPES: Final = ("geometry_msgs/msg/TwistStamped", "geometry_msgs/msg/Twist")

EventKind = Literal["lidar", "color", "depth", "info", "tf", "tf_static", "odom", "cmd_vel"]


@dataclass(frozen=True, kw_only=True, slots=True)
class TopicChoice:
    """The topics read, by role (None: the bag has none)."""

    lidar: str | None = None
    color: str | None = None
    depth: str | None = None
    info: str | None = None
    tf: tuple[str, ...] = ()
    tf_static: tuple[str, ...] = ()
    #: Wheel odometry (nav_msgs/Odometry) and the velocity command (Twist[Stamped]).
    odom: str | None = None
    cmd_vel: str | None = None

    def roles(self) -> dict[str, EventKind]:
        """Topic -> role, for every chosen topic."""
        out: dict[str, EventKind] = dict.fromkeys(self.tf, "tf")
        out.update(dict.fromkeys(self.tf_static, "tf_static"))
        for role in ("lidar", "color", "depth", "info", "odom", "cmd_vel"):
            topic = getattr(self, role)
            if topic is not None:
                out[topic] = role
        return out

    def describe(self) -> str:
        parts = [
            f"{role} {getattr(self, role) or '(none)'}"
            for role in ("lidar", "color", "depth", "info")
        ]
        parts.append(f"tf {', '.join(self.tf + self.tf_static) or '(none)'}")
        if self.odom or self.cmd_vel:
            parts.append(f"odom {self.odom or '(none)'}; cmd_vel {self.cmd_vel or '(none)'}")
        return "; ".join(parts)


@dataclass(frozen=True, slots=True)
class BagEvent:
    """One message of a chosen topic: role, topic, log time (ns), the deserialised message."""

    kind: EventKind
    topic: str
    log_ns: int
    msg: Any
    #: The serialised message as stored (CDR for rosbag2, ROS 1 wire format for ROS 1).
    raw: Any = None
    msgtype: str = ""


@dataclass(slots=True)
class _Counts:
    read: dict[str, int] = field(default_factory=dict)
    undecodable: dict[str, int] = field(default_factory=dict)


# Errors a broken file raises from inside rosbags' readers (translated to BagError).
_READ_ERRORS: tuple[type[BaseException], ...] = (
    sqlite3.DatabaseError,
    struct.error,
    EOFError,
    OSError,
    ValueError,
    KeyError,
    IndexError,
    AssertionError,
)


def _reader_errors() -> tuple[type[BaseException], ...]:
    from rosbags.highlevel import AnyReaderError
    from rosbags.rosbag1 import ReaderError as ReaderError1
    from rosbags.rosbag2 import ReaderError as ReaderError2

    from service.ros2.mcap_recover import TruncatedMcapError
    from service.ros2.ros1_recover import TruncatedRos1Error

    extra: list[type[BaseException]] = [
        AnyReaderError,
        ReaderError1,
        ReaderError2,
        TruncatedMcapError,
        TruncatedRos1Error,
    ]
    # lz4 (ROS 1 chunks, MCAP chunks) raises RuntimeError on a bad frame.
    extra.append(RuntimeError)
    # The mcap package's reader (truncated MCAP) and its zstd.
    from mcap.exceptions import McapError

    extra.append(McapError)
    try:
        import zstandard

        extra.append(zstandard.ZstdError)
    except (ImportError, AttributeError):  # pragma: no cover
        pass
    try:
        from backports import zstd as _zstd  # rosbags' zstd on Python < 3.14

        extra.append(_zstd.ZstdError)
    except (ImportError, AttributeError):  # pragma: no cover
        pass
    return (*extra, *_READ_ERRORS)


class Bag:
    """An open bag. Use as a context manager; see the module docstring.

    Attributes, once open: ``topics`` (topic -> (message type, count)),
    ``start_ns``, ``end_ns`` (log times), ``counts`` (messages read and
    undecodable per topic).
    """

    def __init__(self, path: str | Path) -> None:
        self.path = Path(path)
        self.notes: list[str] = []
        if not self.path.exists():
            msg = f"{self.path}: no such file or directory"
            raise BagError(msg)
        if self.path.is_dir() and not (self.path / "metadata.yaml").exists():
            found = sorted(p for p in self.path.iterdir() if p.suffix in (".db3", ".mcap", ".bag"))
            if len(found) != 1:
                names = ", ".join(p.name for p in found)
                hint = f"; pass one file: {names}" if found else ""
                msg = f"{self.path}: a folder without metadata.yaml is not a rosbag2 bag{hint}"
                raise BagError(msg)
            # `ros2 bag record` writes metadata.yaml on close: a killed recording has
            # none, but its one storage file is readable on its own.
            self.notes.append(f"{self.path} has no metadata.yaml: reading {found[0].name}")
            self.path = found[0]
        known = self.path.suffix in (".db3", ".mcap", ".bag") or self._active()
        if not self.path.is_dir() and not known:
            msg = (
                f"{self.path}: unknown bag format {self.path.suffix!r} "
                "(expected .db3, .mcap, .bag or a rosbag2 folder)"
            )
            raise BagError(msg)
        self._errors = _reader_errors()
        self._reader: Any = None
        self.topics: dict[str, tuple[str, int]] = {}
        self.start_ns = 0
        self.end_ns = 0
        self.counts = _Counts()
        self.format = (
            "ros1"
            if self.path.suffix == ".bag" or self._active()
            else "rosbag2 " + ("folder" if self.path.is_dir() else self.path.suffix[1:])
        )

    def _active(self) -> bool:
        """A ROS 1 recording still being written (or cut off): ``name.bag.active``."""
        return self.path.name.endswith(".bag.active")

    # -- life cycle ----------------------------------------------------------------
    def open(self) -> Bag:
        from rosbags.highlevel import AnyReader
        from rosbags.typesys import Stores, get_typestore

        reader: Any
        if self._active():
            # rosbags would take ".active" for rosbag2; it has no index anyway.
            return self._opened(self._recover(BagError("an unfinished recording (.bag.active)")))
        try:
            reader = AnyReader([self.path], default_typestore=get_typestore(Stores.ROS2_JAZZY))
            reader.open()
        except FileNotFoundError as exc:
            raise BagError(f"{self.path}: {exc}") from None
        except self._errors as exc:
            reader = self._recover(exc)
        return self._opened(reader)

    def _opened(self, reader: Any) -> Bag:
        self._reader = reader
        self.start_ns, self.end_ns = int(reader.start_time), int(reader.end_time)
        self.topics = {c.topic: (c.msgtype, 0) for c in reader.connections}
        for c in reader.connections:
            mt, n = self.topics[c.topic]
            self.topics[c.topic] = (mt, n + int(c.msgcount))
        return self

    def _recover(self, exc: BaseException) -> Any:
        """A truncated MCAP (no summary) or an unindexed ROS 1 bag is read record by
        record; anything else is an error."""
        from service.ros2.mcap_recover import RecoveredMcap
        from service.ros2.ros1_recover import RecoveredRos1

        why = _why(exc)
        if self.format == "ros1":
            unindexed = any(w in why for w in ("not indexed", "index looks damaged", "active"))
            if not unindexed:
                msg = f"{self.path}: cannot open the {self.format} bag: {why}"
                raise BagError(msg) from None
            try:
                ros1 = RecoveredRos1(self.path)
            except (OSError, ValueError) as err:
                msg = f"{self.path}: cannot open the {self.format} bag: {why} ({err})"
                raise BagError(msg) from None
            self.notes.append(
                f"{self.path} has no index ({why.rstrip('.')}): reading its "
                f"{ros1.messages_before_cut} complete messages in file order"
            )
            return ros1
        mcaps = sorted(self.path.glob("*.mcap")) if self.path.is_dir() else [self.path]
        summary_lost = any(w in why for w in ("end magic", "footer", "summary", "Truncated"))
        if len(mcaps) != 1 or mcaps[0].suffix != ".mcap" or not summary_lost:
            msg = f"{self.path}: cannot open the {self.format} bag: {why}"
            raise BagError(msg) from None
        try:
            reader = RecoveredMcap(mcaps[0])
        except (OSError, ValueError) as err:
            msg = f"{self.path}: cannot open the {self.format} bag: {why} ({err})"
            raise BagError(msg) from None
        self.notes.append(
            f"{mcaps[0]} has no summary ({why.rstrip('.')}): reading its "
            f"{reader.messages_before_cut} complete messages in file order"
        )
        return reader

    def close(self) -> None:
        if self._reader is not None:
            reader, self._reader = self._reader, None
            try:
                reader.close()
            except self._errors as exc:
                log.warning("closing %s: %s", self.path, _why(exc))

    def __enter__(self) -> Bag:
        return self.open()

    def __exit__(self, *exc: object) -> None:
        self.close()

    @property
    def duration_s(self) -> float:
        """Log time from the first to the last message, seconds."""
        return max(0, self.end_ns - self.start_ns) / 1e9

    @property
    def reader(self) -> Any:
        if self._reader is None:
            msg = f"{self.path}: the bag is not open"
            raise BagError(msg)
        return self._reader

    # -- topics ------------------------------------------------------------------------
    def _first(self, topic: str) -> Any | None:
        """The first message of ``topic``, deserialised (None if it has none or fails)."""
        conns = [c for c in self.reader.connections if c.topic == topic]
        try:
            for c, _t, raw in self.reader.messages(connections=conns):
                return self.reader.deserialize(memoryview(raw), c.msgtype)
        except self._errors as exc:
            log.warning("%s: cannot read the first message of %s: %s", self.path, topic, _why(exc))
        return None

    def _image_role(self, topic: str, msgtype: str) -> Literal["color", "depth"] | None:
        first = self._first(topic)
        if first is None:
            return None
        if msgtype == COMPRESSED_IMAGE:
            return "depth" if is_depth_format(str(first.format)) else "color"
        enc = str(first.encoding)
        if enc in DEPTH_ENCODINGS:
            return "depth"
        if enc in COLOR_ENCODINGS:
            return "color"
        return None

    def choose(
        self,
        *,
        lidar: str | None = None,
        color: str | None = None,
        depth: str | None = None,
        info: str | None = None,
    ) -> TopicChoice:
        """Pick the topics (module docstring); a named topic must exist with a fitting type."""
        order = [c.topic for c in self.reader.connections]
        order = list(dict.fromkeys(order))  # first connection order, unique
        types = {t: self.topics[t][0] for t in order}

        def check(topic: str, role: str, allowed: Sequence[str]) -> str:
            if topic not in types:
                listing = ", ".join(f"{t} ({types[t]})" for t in order) or "none"
                msg = f"{self.path}: --{role}-topic {topic} is not in the bag (topics: {listing})"
                raise BagError(msg)
            if types[topic] not in allowed:
                want = " or ".join(allowed)
                msg = f"{self.path}: --{role}-topic {topic} is {types[topic]}, expected {want}"
                raise BagError(msg)
            return topic

        images = (IMAGE, COMPRESSED_IMAGE)
        if lidar is not None:
            lidar = check(lidar, "lidar", (POINTCLOUD2,))
        else:
            lidar = next((t for t in order if types[t] == POINTCLOUD2), None)
        if color is not None:
            color = check(color, "color", images)
        if depth is not None:
            depth = check(depth, "depth", (IMAGE, COMPRESSED_IMAGE))
        if color is None or depth is None:
            for t in order:
                if types[t] not in images or t in (color, depth):
                    continue
                role = self._image_role(t, types[t])
                if role == "color" and color is None:
                    color = t
                elif role == "depth" and depth is None:
                    depth = t
        if info is not None:
            info = check(info, "info", (CAMERA_INFO,))
        else:
            infos = [t for t in order if types[t] == CAMERA_INFO]
            ns = color.rsplit("/", 1)[0] if color else None
            info = next((t for t in infos if ns is not None and t.rsplit("/", 1)[0] == ns), None)
            info = info or (infos[0] if infos else None)
        tfs = [t for t in order if types[t] in _TF_TYPES]
        static = tuple(t for t in tfs if t.rstrip("/").endswith("tf_static"))
        dynamic = tuple(t for t in tfs if t not in static)
        # Odometry: the first Odometry topic; commands: /cmd_vel if it is there, else the first.
        odom = next((t for t in order if types[t] == ODOMETRY), None)
        twists = [t for t in order if types[t] in _TWIST_TYPES]
        cmd_vel = next((t for t in twists if t.rstrip("/").endswith("cmd_vel")), None)
        cmd_vel = cmd_vel or (twists[0] if twists else None)
        return TopicChoice(
            lidar=lidar, color=color, depth=depth, info=info, tf=dynamic, tf_static=static,
            odom=odom, cmd_vel=cmd_vel,
        )  # fmt: skip

    def skipped(self, choice: TopicChoice) -> dict[str, dict[str, Any]]:
        """The topics not read, with their type, message count and why."""
        roles = choice.roles()
        known = {POINTCLOUD2, IMAGE, COMPRESSED_IMAGE, CAMERA_INFO, *_TF_TYPES, ODOMETRY,
                 *_TWIST_TYPES}  # fmt: skip
        out: dict[str, dict[str, Any]] = {}
        for topic, (mt, n) in self.topics.items():
            if topic in roles:
                continue
            why = "another topic of this type was chosen" if mt in known else "unknown type"
            out[topic] = {"type": mt, "messages": n, "reason": why}
        return out

    # -- messages ------------------------------------------------------------------------
    def events(
        self,
        choice: TopicChoice,
        *,
        start_ns: int | None = None,
        stop_ns: int | None = None,
        cloud_views: bool = False,
        cpu: dict[str, float] | None = None,
    ) -> Iterator[BagEvent]:
        """The chosen topics' messages in log-time order, deserialised.

        A message that does not deserialise is counted (``counts.undecodable``)
        and skipped. A read failure (truncated or corrupt file) raises BagError
        after everything before it was yielded.
        cloud_views: an indexed MCAP bag's payloads are views of the mapped file
        (:func:`service.ros2.mcap_views.view_messages`), and a rosbag2 bag's
        PointCloud2 messages are parsed by hand
        (:func:`service.ros2.cdr_cloud.pointcloud2_from_cdr`: the same
        attributes, ``data`` a view of the stored bytes) instead of by rosbags;
        bytes that do not parse go to rosbags, which decides as before.
        cpu: if given, the calling thread's CPU time (s) is added to ``cpu["read"]``
        (reading and decompressing the bag) and ``cpu["decode"]`` (bytes to message).
        """
        # Only rosbag2 stores CDR; a ROS 1 bag's wire format is rosbags' to read.
        views = cloud_views and self.format != "ros1"
        roles = choice.roles()
        conns = [c for c in self.reader.connections if c.topic in roles]
        if not conns:
            return
        # Views of the mapped file where it is indexed MCAP (service/ros2/mcap_views.py:
        # the same messages, no copy of a 6 MB scan); rosbags reads anything else.
        it = (view_messages(self.reader, conns, start_ns, stop_ns) if views else None) or (
            self.reader.messages(connections=conns, start=start_ns, stop=stop_ns)
        )
        last_ns = self.start_ns
        n = 0
        clock = time.thread_time
        t_read = t_decode = 0.0
        try:
            while True:
                t0 = clock()
                try:
                    item = next(it)
                except StopIteration:
                    return
                except self._errors as exc:
                    at = (last_ns - self.start_ns) / 1e9
                    msg = (
                        f"{self.path}: the bag is corrupt or truncated after {n} messages "
                        f"({at:.2f} s into it): {_why(exc)}"
                    )
                    raise BagError(msg) from None
                t1 = clock()
                t_read += t1 - t0
                ev = self._decoded(item, roles, views)
                t_decode += clock() - t1
                n += 1
                last_ns = int(item[1])
                if ev is not None:
                    yield ev
        finally:
            if cpu is not None:
                cpu["read"] = cpu.get("read", 0.0) + t_read
                cpu["decode"] = cpu.get("decode", 0.0) + t_decode

    def _decoded(self, item: Any, roles: dict[str, EventKind], views: bool) -> BagEvent | None:
        """One message read from the bag as an event; None if it does not deserialise
        (counted in ``counts.undecodable``)."""
        read = self.counts.read
        bad = self.counts.undecodable
        conn, t, raw = item
        try:
            # A memoryview: rosbags slices the CDR payload, and slicing bytes
            # would copy a 6 MB scan.
            msg_obj = None
            if views and conn.msgtype == POINTCLOUD2:
                try:
                    msg_obj = pointcloud2_from_cdr(raw)
                except ConversionError:
                    msg_obj = None  # rosbags says what is wrong with it
            if msg_obj is None:
                msg_obj = self.reader.deserialize(memoryview(raw), conn.msgtype)
        except self._errors as exc:
            bad[conn.topic] = bad.get(conn.topic, 0) + 1
            log.warning(
                "%s: skipping an undecodable %s on %s: %s",
                self.path,
                conn.msgtype,
                conn.topic,
                _why(exc),
            )
            return None
        read[conn.topic] = read.get(conn.topic, 0) + 1
        return BagEvent(roles[conn.topic], conn.topic, int(t), msg_obj, raw, conn.msgtype)


def _why(exc: BaseException) -> str:
    text = str(exc) or type(exc).__name__
    return text if len(text) < 300 else text[:300] + "..."
