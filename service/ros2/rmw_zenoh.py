"""ROS 2 over Zenoh without ROS: rmw_zenoh's keys, attachments and liveliness tokens.

What a ROS 2 node on ``rmw_zenoh_cpp`` expects, written from its source
(``liveliness_utils.cpp``, ``attachment_helpers.cpp``,
``rmw_publisher_data.cpp``, ``rmw_subscription_data.cpp``, ``qos.cpp``).
**Versions**: Jazzy ``rmw_zenoh_cpp >= 0.2.4``, Kilted ``>= 0.6.0`` (and
Rolling after them). Those releases changed the attachment to the binary
form below ("Change serialization format in attachment_helpers.cpp",
ros2/rmw_zenoh #605 for Jazzy, #601 for Kilted; CHANGELOG.rst of
ros2-gbp/rmw_zenoh-release). Before them (Jazzy 0.2.0-0.2.3, Rolling 0.5.0
and earlier) every attachment was *string-keyed*: the zenoh-ext
serialisation of ``"sequence_number", int64, "source_timestamp", int64,
"source_gid", uint8[16]``, and their ``AttachmentData(const zenoh::Bytes &)``
throws ``std::runtime_error("sequence_number is not found in the
attachment.")`` on ours. Before 0.2.2 (Jazzy) there is no advanced pub/sub
("Introduce the advanced publisher and subscriber", #469), so no latched map
for late joiners. A :class:`Ros2Subscription` that receives a string-keyed
attachment (an old peer, which cannot read ours) logs one error naming these
floors (then at most one per :data:`LEGACY_LOG_PERIOD_S`) and counts them in
``legacy_attachments``; the sample itself is used as usual.

* **data key** ``<domain>/<topic without leading slash>/<dds type>/<type hash>``,
  e.g. ``0/traversability/nav_msgs::msg::dds_::OccupancyGrid_/RIHS01_8d34...``;
  the payload is the CDR message (4-byte encapsulation header first);
* **attachment** of every sample, 33 bytes (zenoh-ext serialisation of
  ``int64 sequence_number, int64 source_timestamp, uint8[16] gid``): int64 LE
  sequence number (from 1, +1 per message), int64 LE source timestamp (ns,
  wall clock), ``0x10`` (the array length, LEB128), the 16-byte publisher gid;
* **liveliness tokens** (discovery: ``ros2 topic list`` / ``ros2 node list``
  are built from them)::

      @ros2_lv/<domain>/<zid>/<node id>/<entity id>/<NN|MP|MS>/<enclave>/<namespace>/<node>
          [/<topic>/<dds type>/<type hash>/<qos>]

  with ``/`` inside a name written ``%`` (``/`` namespace -> ``%``); the gid
  is the XXH3-128 hash of the token's key (low 64 bits first, each LE);
* **QoS** in the token: ``<reliability>:<durability>:<history>,<depth>:
  <deadline s>,<ns>:<lifespan s>,<ns>:<liveliness>,<lease s>,<ns>``, each
  value written only where it differs from rmw_zenoh's default (reliable,
  volatile, keep last 42, infinite durations, automatic liveliness), so a
  TRANSIENT_LOCAL depth-1 map topic reads ``:1:,1:,:,:,,`` (as Nav2's
  map_server declares ``/map``);
* **TRANSIENT_LOCAL**: the publisher is a zenoh-ext advanced publisher with a
  cache of ``depth`` samples, publisher detection and sporadic heartbeats
  (500 ms); the subscriber an advanced subscriber with history (late
  publisher detection) and heartbeat recovery. A plain subscriber on the same
  key still gets the live samples.

The **zenoh-bridge-ros2dds** key style (``style="ros2dds"``) is the other
way ROS 2 data travels over Zenoh: the key is the topic without its leading
slash, the payload raw CDR, no attachment and no tokens (the bridge does its
own discovery over DDS).

rmw_zenoh sessions are peers that meet through a router (default
``tcp/localhost:7447``, gossip scouting on). Join that router as a client
(``--zenoh-mode client --zenoh-connect tcp/localhost:7447``, what ``--ros2``
does by default) and the router relays between us and every ROS node.
"""

from __future__ import annotations

import itertools
import logging
import struct
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Final, Literal, Self

from service.ros2.errors import Ros2Error
from service.ros2.msgdefs import type_hash
from service.runtime.bus import Bus, Congestion, LivelinessToken, Publisher, Sample, Subscription

__all__ = [
    "ATTACHMENT_SIZE",
    "DEFAULT_QOS",
    "LEGACY_LOG_PERIOD_S",
    "MAP_QOS",
    "RMW_ZENOH_FLOORS",
    "SENSOR_QOS",
    "TF_QOS",
    "TF_STATIC_QOS",
    "Attachment",
    "KeyStyle",
    "LegacyAttachments",
    "QoS",
    "Ros2Node",
    "Ros2Publisher",
    "Ros2Subscription",
    "dds_type",
    "decode_attachment",
    "decode_string_keyed_attachment",
    "encode_attachment",
    "entity_gid",
    "liveliness_key",
    "mangle",
    "msgtype_of_dds",
    "qos_for",
    "resolve_topic",
    "rmw_zenoh_congestion",
    "topic_key",
]

log = logging.getLogger(__name__)

KeyStyle = Literal["rmw_zenoh", "ros2dds"]
ADMIN_SPACE: Final = "@ros2_lv"
ATTACHMENT_SIZE: Final = 33
_ATTACHMENT: Final = struct.Struct("<qqB16s")
_GID_LEN: Final = 16

# rmw's enum values (rmw/types.h), as rmw_zenoh writes them into tokens.
_RELIABILITY: Final = {"reliable": 1, "best_effort": 2}
_DURABILITY: Final = {"transient_local": 1, "volatile": 2}
_HISTORY: Final = {"keep_last": 1, "keep_all": 2}
_ZENOH_DEFAULT_DEPTH: Final = 42  # rmw_zenoh's qos.cpp

Reliability = Literal["reliable", "best_effort"]
Durability = Literal["transient_local", "volatile"]
History = Literal["keep_last", "keep_all"]


class Ros2TopicError(Ros2Error, ValueError):
    """A topic, namespace or node name that ROS 2 would not accept."""


# --- names and keys -------------------------------------------------------------------


def dds_type(msgtype: str) -> str:
    """``nav_msgs/msg/OccupancyGrid`` -> ``nav_msgs::msg::dds_::OccupancyGrid_``."""
    parts = msgtype.split("/")
    if len(parts) != 3 or not all(parts):
        msg = f"message type {msgtype!r} is not of the form pkg/msg/Name"
        raise Ros2TopicError(msg)
    pkg, kind, name = parts
    return f"{pkg}::{kind}::dds_::{name}_"


def msgtype_of_dds(dds: str) -> str:
    """The inverse of :func:`dds_type`: ``pkg::msg::dds_::Name_`` -> ``pkg/msg/Name``."""
    parts = dds.split("::")
    if len(parts) != 4 or parts[2] != "dds_" or not parts[3].endswith("_"):
        msg = f"{dds!r} is not a DDS type name (pkg::msg::dds_::Name_)"
        raise Ros2TopicError(msg)
    return f"{parts[0]}/{parts[1]}/{parts[3][:-1]}"


def _check_name(what: str, name: str) -> None:
    bad = set(name) - set("abcdefghijklmnopqrstuvwxyzABCDEFGHIJKLMNOPQRSTUVWXYZ0123456789_/~")
    if not name or bad or "//" in name:
        msg = f"{what} {name!r} is not a valid ROS 2 name (letters, digits, _ and / only)"
        raise Ros2TopicError(msg)


def normalize_namespace(namespace: str) -> str:
    """``robot1``, ``/robot1/`` -> ``/robot1``; empty or ``/`` -> ``/``."""
    ns = "/" + namespace.strip("/") if namespace.strip("/") else "/"
    if ns != "/":
        _check_name("namespace", ns)
    return ns


def resolve_topic(name: str, namespace: str = "/") -> str:
    """The absolute topic: ``name`` if it starts with ``/``, else under ``namespace``."""
    _check_name("topic", name)
    if name.startswith("/"):
        return name.rstrip("/") or name
    ns = normalize_namespace(namespace)
    return (ns.rstrip("/") + "/" + name).rstrip("/")


def mangle(name: str) -> str:
    """A name as one key chunk: every ``/`` becomes ``%`` (rmw_zenoh's ``mangle_name``)."""
    return name.replace("/", "%")


def topic_key(
    domain: int,
    topic: str,
    msgtype: str,
    *,
    style: KeyStyle = "rmw_zenoh",
    hash_: str | None = None,
) -> str:
    """The Zenoh key of ``topic`` (absolute) carrying ``msgtype``."""
    stripped = topic.strip("/")
    if style == "ros2dds":
        return stripped
    return f"{domain}/{stripped}/{dds_type(msgtype)}/{hash_ or type_hash(msgtype)}"


@dataclass(frozen=True, kw_only=True, slots=True)
class QoS:
    """The QoS of a publisher or subscription (what goes into its liveliness token)."""

    reliability: Reliability = "reliable"
    durability: Durability = "volatile"
    history: History = "keep_last"
    depth: int = 10

    def __post_init__(self) -> None:
        if self.reliability not in _RELIABILITY:
            msg = f"QoS.reliability must be one of {sorted(_RELIABILITY)}, got {self.reliability!r}"
            raise ValueError(msg)
        if self.durability not in _DURABILITY:
            msg = f"QoS.durability must be one of {sorted(_DURABILITY)}, got {self.durability!r}"
            raise ValueError(msg)
        if self.history not in _HISTORY:
            msg = f"QoS.history must be one of {sorted(_HISTORY)}, got {self.history!r}"
            raise ValueError(msg)
        if not isinstance(self.depth, int) or self.depth < 0:
            msg = f"QoS.depth must be an int >= 0, got {self.depth!r}"
            raise ValueError(msg)

    @property
    def transient_local(self) -> bool:
        return self.durability == "transient_local"

    def keyexpr(self) -> str:
        """rmw_zenoh's ``qos_to_keyexpr``: defaults left empty (durations are infinite)."""
        rel = "" if self.reliability == "reliable" else str(_RELIABILITY[self.reliability])
        dur = "" if self.durability == "volatile" else str(_DURABILITY[self.durability])
        hist = "" if self.history == "keep_last" else str(_HISTORY[self.history])
        # depth 0 means "the middleware's default" (42), written as the default: empty.
        depth = "" if self.depth in (0, _ZENOH_DEFAULT_DEPTH) else str(self.depth)
        return f"{rel}:{dur}:{hist},{depth}:,:,:,,"


#: Maps: latched (TRANSIENT_LOCAL), depth 1, reliable, as Nav2's StaticLayer subscribes.
MAP_QOS: Final = QoS(durability="transient_local", depth=1)
#: rclcpp's SensorDataQoS: best effort, depth 5.
SENSOR_QOS: Final = QoS(reliability="best_effort", depth=5)
#: tf2's listener on /tf: reliable, depth 100.
TF_QOS: Final = QoS(depth=100)
#: tf2's static listener on /tf_static: reliable, transient local, depth 1.
TF_STATIC_QOS: Final = QoS(durability="transient_local", depth=1)
#: rclcpp's default (reliable, volatile, depth 10).
DEFAULT_QOS: Final = QoS()

_SENSOR_TYPES: Final = frozenset(
    {
        "sensor_msgs/msg/PointCloud2",
        "sensor_msgs/msg/Image",
        "sensor_msgs/msg/CompressedImage",
        "sensor_msgs/msg/LaserScan",
        "sensor_msgs/msg/Imu",
    }
)


def qos_for(topic: str, msgtype: str) -> QoS:
    """The QoS a ROS 2 driver usually offers on ``topic`` (for republishing a bag).

    ``/tf_static``: transient local depth 1 (tf2's static broadcaster); ``/tf``:
    depth 100; sensor streams: SensorDataQoS; maps: transient local; the rest
    rclcpp's default.
    """
    name = topic.rstrip("/").rsplit("/", 1)[-1]
    if name == "tf_static":
        return TF_STATIC_QOS
    if name == "tf":
        return TF_QOS
    if msgtype in _SENSOR_TYPES:
        return SENSOR_QOS
    if msgtype == "nav_msgs/msg/OccupancyGrid":
        return MAP_QOS
    return DEFAULT_QOS


def rmw_zenoh_congestion(qos: QoS) -> Congestion:
    """The congestion control rmw_zenoh declares a publisher of ``qos`` with.

    ``rmw_zenoh_cpp/src/detail/rmw_publisher_data.cpp``, ``PublisherData::make``:
    ``Z_CONGESTION_CONTROL_DROP``, and BLOCK only for KEEP_ALL + RELIABLE; so a
    KEEP_LAST put never waits on a stalled subscriber.
    """
    return "block" if qos.history == "keep_all" and qos.reliability == "reliable" else "drop"


# --- attachments and gids -------------------------------------------------------------


@dataclass(frozen=True, slots=True)
class Attachment:
    """rmw_zenoh's per-sample metadata. source_timestamp_ns: publisher's wall clock."""

    sequence_number: int
    source_timestamp_ns: int
    gid: bytes


def encode_attachment(sequence_number: int, source_timestamp_ns: int, gid: bytes) -> bytes:
    """The 33 attachment bytes of one sample (see the module docstring)."""
    if len(gid) != _GID_LEN:
        msg = f"a gid has {_GID_LEN} bytes, got {len(gid)}"
        raise ValueError(msg)
    return _ATTACHMENT.pack(sequence_number, source_timestamp_ns, _GID_LEN, gid)


def decode_attachment(data: bytes | None) -> Attachment | None:
    """The attachment of a sample, or None if it is not rmw_zenoh's 33 bytes."""
    if data is None or len(data) != ATTACHMENT_SIZE:
        return None
    seq, stamp, n, gid = _ATTACHMENT.unpack(data)
    if n != _GID_LEN:
        return None
    return Attachment(seq, stamp, gid)


#: The keys of rmw_zenoh_cpp's string-keyed attachment (Jazzy 0.2.0-0.2.3, Rolling <= 0.5.0).
_LEGACY_KEYS: Final = (b"sequence_number", b"source_timestamp", b"source_gid")
#: The floors that write (and read) the binary attachment; named in the error.
RMW_ZENOH_FLOORS: Final = "rmw_zenoh_cpp >= 0.2.4 on Jazzy, >= 0.6.0 on Kilted"


def _leb128(data: bytes, pos: int) -> tuple[int, int]:
    """zenoh-ext's length prefix (unsigned LEB128) at ``pos``: (value, next position)."""
    value = shift = 0
    while pos < len(data) and shift < 64:
        byte = data[pos]
        pos += 1
        value |= (byte & 0x7F) << shift
        if not byte & 0x80:
            return value, pos
        shift += 7
    msg = "truncated LEB128 length"
    raise ValueError(msg)


def _legacy_field(data: bytes, pos: int, key: bytes, size: int) -> tuple[bytes, int]:
    """One ``key`` string then ``size`` value bytes at ``pos``; ValueError if not there."""
    n, pos = _leb128(data, pos)
    if data[pos : pos + n] != key:
        msg = f"no {key.decode()} key"
        raise ValueError(msg)
    pos += n
    if pos + size > len(data):
        msg = f"{key.decode()} truncated"
        raise ValueError(msg)
    return data[pos : pos + size], pos + size


def decode_string_keyed_attachment(data: bytes | None) -> Attachment | None:
    """An attachment in the form older rmw_zenoh_cpp writes, or None if it is not one.

    As ``AttachmentData(const zenoh::Bytes &)`` of Jazzy 0.2.3 reads it
    (``src/detail/attachment_helpers.cpp``): the zenoh-ext strings
    ``sequence_number``, ``source_timestamp``, ``source_gid`` (LEB128 length,
    UTF-8), each followed by its value: int64 LE, int64 LE, and the gid as a
    LEB128 length (16) and 16 bytes.
    """
    if data is None or len(data) <= ATTACHMENT_SIZE:
        return None
    try:
        seq, pos = _legacy_field(data, 0, b"sequence_number", 8)
        stamp, pos = _legacy_field(data, pos, b"source_timestamp", 8)
        gid, pos = _legacy_field(data, pos, b"source_gid", 1 + _GID_LEN)
    except ValueError:
        return None
    if gid[0] != _GID_LEN or pos != len(data):
        return None
    return Attachment(struct.unpack("<q", seq)[0], struct.unpack("<q", stamp)[0], gid[1:])


#: After the first error about old peers, at most one more line per this period (s).
LEGACY_LOG_PERIOD_S: Final = 60.0


class LegacyAttachments:
    """Samples from peers on an rmw_zenoh_cpp older than the floors: counted, logged rarely.

    The first one is logged at once as an error that names the topic, the
    peer (its gid) and the floors; later ones are counted, and at most one
    line per ``period_s`` says how many came since. ``count``: all of them;
    ``peers``: the distinct publisher gids seen.
    """

    def __init__(
        self, *, period_s: float = LEGACY_LOG_PERIOD_S, clock: Callable[[], float] = time.monotonic
    ) -> None:
        self.period_s = period_s
        self.clock = clock
        self.count = 0
        self.peers: set[bytes] = set()
        self._last_log: float | None = None
        self._since = 0

    def seen(self, topic: str, att: Attachment) -> None:
        self.count += 1
        self.peers.add(att.gid)
        now = self.clock()
        if self._last_log is not None and now - self._last_log < self.period_s:
            self._since += 1
            return
        more = ""
        if self._last_log is not None:
            more = f" ({self._since} more such samples since the last report)"
        self._last_log, self._since = now, 0
        log.error(
            "ROS 2 peer %s publishes %s with the string-keyed attachment of rmw_zenoh_cpp "
            "before 0.2.4 (Jazzy) / 0.6.0 (Kilted): it cannot read travmap's attachment, so "
            "its subscribers throw on every sample travmap publishes. Upgrade rmw_zenoh_cpp on "
            "that machine (%s); its data is still used here%s. %d peer(s) so far.",
            att.gid.hex(), topic, RMW_ZENOH_FLOORS, more, len(self.peers),
        )  # fmt: skip


def entity_gid(liveliness: str) -> bytes:
    """The 16-byte gid rmw_zenoh derives from an entity's liveliness key (XXH3-128)."""
    import xxhash

    h = xxhash.xxh3_128_intdigest(liveliness.encode())
    # memcpy(low64) then memcpy(high64) on a little-endian machine == the 128-bit int, LE.
    return h.to_bytes(16, "little")


@dataclass(frozen=True, kw_only=True, slots=True)
class NodeInfo:
    domain: int
    namespace: str
    name: str
    enclave: str = "/"


def liveliness_key(
    *,
    zid: str,
    node_id: int,
    entity_id: int,
    kind: Literal["NN", "MP", "MS"],
    node: NodeInfo,
    topic: str | None = None,
    msgtype: str | None = None,
    qos: QoS | None = None,
) -> str:
    """The liveliness token key of a node (``NN``), publisher (``MP``) or subscription (``MS``)."""
    parts = [
        ADMIN_SPACE,
        str(node.domain),
        zid,
        str(node_id),
        str(entity_id),
        kind,
        mangle(node.enclave),
        mangle(node.namespace),
        mangle(node.name),
    ]
    if kind != "NN":
        if topic is None or msgtype is None or qos is None:
            msg = f"a {kind} token needs a topic, a type and a QoS"
            raise ValueError(msg)
        parts += [mangle(topic), dds_type(msgtype), type_hash(msgtype), qos.keyexpr()]
    return "/".join(parts)


# --- entities on a bus ----------------------------------------------------------------


class Ros2Publisher:
    """Publishes CDR messages of one type on one topic, as an rmw_zenoh publisher does."""

    def __init__(
        self,
        pub: Publisher,
        *,
        topic: str,
        msgtype: str,
        qos: QoS,
        gid: bytes,
        token: LivelinessToken | None,
        attach: bool,
    ) -> None:
        self._pub = pub
        self.topic = topic
        self.msgtype = msgtype
        self.qos = qos
        self.gid = gid
        self.key = pub.key
        self._token = token
        self._attach = attach
        self._seq = itertools.count(1)
        self.sent = 0
        self.bytes = 0

    def put(self, cdr: bytes | bytearray) -> None:
        """Publish one serialised message (CDR, encapsulation header included)."""
        att = None
        if self._attach:
            att = encode_attachment(next(self._seq), time.time_ns(), self.gid)
        self._pub.put(cdr, attachment=att)
        self.sent += 1
        self.bytes += len(cdr)

    def close(self) -> None:
        if self._token is not None:
            self._token.close()
        self._pub.close()


class Ros2Subscription:
    """Samples of one topic (all types, or one) from ROS 2 publishers, with its token."""

    def __init__(
        self,
        sub: Subscription,
        *,
        topic: str,
        msgtype: str,
        token: LivelinessToken | None,
        legacy: LegacyAttachments | None = None,
    ) -> None:
        self._sub = sub
        self.topic = topic
        self.msgtype = msgtype
        self.key = sub.key
        self._token = token
        # None: no attachments to check (zenoh-bridge-ros2dds style).
        self._legacy = legacy
        self.legacy_attachments = 0

    @property
    def received(self) -> int:
        return self._sub.received

    @property
    def dropped(self) -> int:
        return self._sub.dropped

    def __aiter__(self) -> Self:
        return self

    async def __anext__(self) -> Sample:
        sample = await self._sub.__anext__()
        if self._legacy is not None and sample.attachment is not None:
            old = decode_string_keyed_attachment(sample.attachment)
            if old is not None:
                self.legacy_attachments += 1
                self._legacy.seen(self.topic, old)
        return sample

    def close(self) -> None:
        if self._token is not None:
            self._token.close()
        self._sub.close()


@dataclass
class Ros2Node:
    """One ROS 2 node on a :class:`~service.runtime.bus.Bus`: its token and its entities.

    ``open()`` declares the node's liveliness token; ``publisher`` /
    ``subscription`` add entities with theirs; ``close()`` withdraws them all
    (in reverse). With ``style="ros2dds"`` no tokens or attachments are made.
    """

    bus: Bus
    name: str = "travmap"
    namespace: str = "/"
    domain: int = 0
    style: KeyStyle = "rmw_zenoh"
    node_id: int = 0
    _ids: itertools.count[int] = field(init=False, repr=False)
    _entities: list[Ros2Publisher | Ros2Subscription] = field(init=False, repr=False)
    _token: LivelinessToken | None = field(init=False, default=None, repr=False)
    #: Samples with the old string-keyed attachment, all subscriptions together.
    legacy: LegacyAttachments = field(default_factory=LegacyAttachments, repr=False)

    def __post_init__(self) -> None:
        _check_name("node name", self.name)
        if "/" in self.name:
            msg = f"node name {self.name!r} must not contain '/'"
            raise Ros2TopicError(msg)
        self.namespace = normalize_namespace(self.namespace)
        if not 0 <= self.domain <= 232:
            msg = f"ROS domain id must be in 0..232, got {self.domain}"
            raise Ros2TopicError(msg)
        if self.style not in ("rmw_zenoh", "ros2dds"):
            msg = f"key style must be 'rmw_zenoh' or 'ros2dds', got {self.style!r}"
            raise ValueError(msg)
        self._ids = itertools.count(self.node_id + 1)
        self._entities = []

    @property
    def info(self) -> NodeInfo:
        return NodeInfo(domain=self.domain, namespace=self.namespace, name=self.name)

    def open(self) -> Self:
        if self.style == "rmw_zenoh" and self._token is None:
            key = liveliness_key(
                zid=self.bus.zid,
                node_id=self.node_id,
                entity_id=self.node_id,
                kind="NN",
                node=self.info,
            )
            self._token = self.bus.liveliness_token(key)
        return self

    def resolve(self, topic: str) -> str:
        return resolve_topic(topic, self.namespace)

    def key(self, topic: str, msgtype: str) -> str:
        return topic_key(self.domain, self.resolve(topic), msgtype, style=self.style)

    def publisher(
        self,
        topic: str,
        msgtype: str,
        qos: QoS = DEFAULT_QOS,
        *,
        congestion: Congestion | None = None,
    ) -> Ros2Publisher:
        """A publisher of ``msgtype`` on ``topic`` (relative names go under the namespace).

        congestion: Zenoh's congestion control; by default BLOCK for reliable
        or transient local QoS (a bag replay loses nothing on a busy link) and
        DROP for best effort. :func:`rmw_zenoh_congestion` gives what rmw_zenoh itself uses.
        """
        name = self.resolve(topic)
        key = topic_key(self.domain, name, msgtype, style=self.style)
        if congestion is None:
            reliable = qos.transient_local or qos.reliability == "reliable"
            congestion = "block" if reliable else "drop"
        if qos.transient_local:
            pub = self.bus.advanced_publisher(key, cache=max(qos.depth, 1), congestion=congestion)
        else:
            pub = self.bus.publisher(key, congestion=congestion)
        token, gid = self._entity_token("MP", name, msgtype, qos)
        p = Ros2Publisher(
            pub,
            topic=name,
            msgtype=msgtype,
            qos=qos,
            gid=gid,
            token=token,
            attach=self.style == "rmw_zenoh",
        )
        self._entities.append(p)
        return p

    def subscription(
        self, topic: str, msgtype: str, qos: QoS = DEFAULT_QOS, *, maxsize: int = 4
    ) -> Ros2Subscription:
        """Samples on ``topic`` of ``msgtype``, from publishers of any type hash.

        The key's hash chunk is a wildcard: a publisher on another ROS 2
        release (a different hash, or Humble's ``TypeHashNotSupported``) is
        still heard. TRANSIENT_LOCAL subscriptions get the publishers' cached
        samples first (late joiners of ``/tf_static`` see the mounts).
        """
        name = self.resolve(topic)
        if self.style == "ros2dds":
            key = topic_key(self.domain, name, msgtype, style="ros2dds")
        else:
            key = f"{self.domain}/{name.strip('/')}/{dds_type(msgtype)}/*"
        history = max(qos.depth, 1) if qos.transient_local else 0
        sub = self.bus.subscribe(key, maxsize=maxsize, history=history)
        token, _ = self._entity_token("MS", name, msgtype, qos)
        s = Ros2Subscription(
            sub,
            topic=name,
            msgtype=msgtype,
            token=token,
            legacy=self.legacy if self.style == "rmw_zenoh" else None,
        )
        self._entities.append(s)
        return s

    def _entity_token(
        self, kind: Literal["MP", "MS"], topic: str, msgtype: str, qos: QoS
    ) -> tuple[LivelinessToken | None, bytes]:
        entity_id = next(self._ids)
        if self.style != "rmw_zenoh":
            return None, entity_id.to_bytes(_GID_LEN, "little")
        key = liveliness_key(
            zid=self.bus.zid,
            node_id=self.node_id,
            entity_id=entity_id,
            kind=kind,
            node=self.info,
            topic=topic,
            msgtype=msgtype,
            qos=qos,
        )
        return self.bus.liveliness_token(key), entity_gid(key)

    def close(self) -> None:
        for e in reversed(self._entities):
            e.close()
        self._entities.clear()
        if self._token is not None:
            self._token.close()
            self._token = None
