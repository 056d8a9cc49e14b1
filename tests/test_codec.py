"""Wire codec: round trips, golden bytes, zero-copy arrays, versioning, hostile input."""

from __future__ import annotations

import dataclasses
import math
import struct
from typing import Any

import msgpack
import numpy as np
import pytest
from hypothesis import HealthCheck, example, given, settings
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp

from schemas import (
    MESSAGE_TYPES,
    CameraInfo,
    CellExplanationMsg,
    CellQuery,
    DepthImage,
    GridMap,
    GridSpec,
    GridWindow,
    Health,
    Image,
    MalformedMessageError,
    MaterialEstimate,
    MaterialInfo,
    Message,
    PointCloud,
    RecognizeRequest,
    RecognizeResult,
    SchemaError,
    SegmentationRequest,
    SegmentationResult,
    Transform,
    Twist,
    UnexpectedSchemaError,
    UnknownSchemaError,
    UnsupportedVersionError,
    decode,
    encode,
)
from schemas.messages import LAYER_KINDS, WIRE_DTYPES

RNG = np.random.default_rng(7)


def assert_same(a: object, b: object, path: str = "msg") -> None:
    """Deep equality for messages: arrays by dtype, shape and values (NaN == NaN)."""
    if isinstance(a, np.ndarray):
        assert isinstance(b, np.ndarray), path
        assert a.dtype == b.dtype, f"{path}: {a.dtype} != {b.dtype}"
        assert a.shape == b.shape, f"{path}: {a.shape} != {b.shape}"
        assert np.array_equal(a, b, equal_nan=a.dtype.kind == "f"), path
    elif dataclasses.is_dataclass(a) and not isinstance(a, type):
        assert type(a) is type(b), path
        for f in dataclasses.fields(a):
            assert_same(getattr(a, f.name), getattr(b, f.name), f"{path}.{f.name}")
    elif isinstance(a, dict):
        assert isinstance(b, dict), path
        assert list(a) == list(b), path
        for k in a:
            assert_same(a[k], b[k], f"{path}[{k!r}]")
    elif isinstance(a, tuple | list):
        assert type(a) is type(b), f"{path}: {type(a)} != {type(b)}"
        assert len(a) == len(b), path
        for i, (x, y) in enumerate(zip(a, b, strict=True)):
            assert_same(x, y, f"{path}[{i}]")
    elif isinstance(a, float) and math.isnan(a):
        assert isinstance(b, float), path
        assert math.isnan(b), path
    else:
        assert a == b, f"{path}: {a!r} != {b!r}"
        assert type(a) is type(b), f"{path}: {type(a)} != {type(b)}"


def _image(h: int = 6, w: int = 8) -> Image:
    return Image(
        stamp_ns=1_700_000_000_123_456_789,
        frame="camera_color_optical_frame",
        encoding="rgb8",
        data=RNG.integers(0, 256, (h, w, 3), dtype=np.uint8),
        seq=41,
    )


def one_of_each() -> list[Message]:
    spec = GridSpec(origin_x=-10.0, origin_y=-5.0, resolution=0.25, width=6, height=4)
    occ = RNG.integers(-1, 101, spec.shape).astype(np.int8)
    alpha = RNG.random(spec.shape, dtype=np.float32)
    alpha[0, 0] = np.nan
    masks = RNG.random((2, 6, 8)) > 0.5
    return [
        PointCloud(
            stamp_ns=5,
            frame="os_sensor",
            xyz=RNG.standard_normal((100, 3)).astype(np.float32),
            fields={
                "intensity": RNG.random(100, dtype=np.float32),
                "ring": RNG.integers(0, 128, 100).astype(np.uint16),
            },
        ),
        _image(),
        Image(
            stamp_ns=2,
            frame="ir",
            encoding="mono8",
            data=np.arange(12, dtype=np.uint8).reshape(3, 4),
        ),
        DepthImage(
            stamp_ns=3,
            frame="depth",
            data=np.arange(6, dtype=np.uint16).reshape(2, 3),
            scale=0.001,
            seq=9,
        ),
        DepthImage(stamp_ns=3, frame="depth", data=np.full((2, 3), np.nan, np.float32)),
        CameraInfo(
            stamp_ns=4,
            frame="camera_color_optical_frame",
            width=848,
            height=480,
            K=np.array([[615.0, 0.0, 424.5], [0.0, 615.5, 239.5], [0.0, 0.0, 1.0]]),
            distortion_model="plumb_bob",
            D=np.array([0.1, -0.2, 0.001, 0.002, 0.05]),
        ),
        Transform.from_translation_quaternion(
            stamp_ns=6,
            parent="map",
            child="os_sensor",
            translation=(1.0, -2.0, 0.5),
            quaternion_xyzw=(0.1, 0.2, 0.3, 0.9),
        ),
        GridMap(
            stamp_ns=7,
            spec=spec,
            layers={"trav": occ, "alpha": alpha, "seen": alpha > 0.5},
            kinds={"trav": "occupancy", "alpha": "angle_rad", "seen": "mask"},
            seq=12,
            window=(1, 3, 0, 6),
        ),
        GridWindow(
            stamp_ns=8,
            spec=spec,
            window=(1, 3, 2, 5),
            layers={"trav": occ[1:3, 2:5].copy(), "alpha": alpha[1:3, 2:5].copy()},
            kinds={"trav": "occupancy", "alpha": "angle_rad"},
            seq=13,
        ),
        MaterialEstimate(
            stamp_ns=8,
            materials=(
                MaterialInfo(name="grass", mu=0.35, confidence=0.8),
                MaterialInfo(name="wet asphalt", mu=0.5),
            ),
            source="gpt-4.1-mini",
            latency_s=3.7,
        ),
        SegmentationRequest(
            request_id="req-1", stamp_ns=9, image=_image(), prompts=("grass", "road")
        ),
        SegmentationRequest(
            request_id="req-2",
            stamp_ns=9,
            jpeg=b"\xff\xd8jpeg",
            jpeg_size=(480, 848),
            prompts=("grass",),
        ),
        RecognizeRequest(
            request_id="rec-1",
            stamp_ns=11,
            jpeg=b"\xff\xd8jpeg",
            hints=(MaterialInfo(name="grass", mu=0.35),),
        ),
        RecognizeResult(
            request_id="rec-1",
            stamp_ns=11,
            model="gpt-4.1-mini",
            latency_s=3.2,
            materials=(MaterialInfo(name="grass", mu=0.35, confidence=0.9),),
        ),
        SegmentationResult(
            request_id="req-1",
            stamp_ns=9,
            prompts=("grass", "road"),
            masks=masks,
            confidences=np.array([0.9, 0.25], np.float32),
            latency_s=0.06,
        ),
        Health(
            node="fusion",
            stamp_ns=10,
            status="ok",
            counters={"scans": 120, "dropped": 0},
            gauges={"p50_ms": 4.5, "lag_s": math.nan},
        ),
        CellQuery(x=12.25, y=-3.5),
        CellExplanationMsg(fields={"alpha_deg": 12.5, "material": "grass", "mu": None, "n": 42}),
        Twist(
            stamp_ns=12,
            frame="base_link",
            linear=np.array([0.6, 0.0, 0.0]),
            angular=np.array([0.0, 0.0, 0.1]),
        ),
    ]


EXAMPLES = one_of_each()

# --- round trips ------------------------------------------------------------------


@pytest.mark.parametrize("msg", EXAMPLES, ids=lambda m: type(m).__name__)
def test_every_message_round_trips(msg: Message) -> None:
    data = encode(msg)
    assert isinstance(data, bytes)
    assert_same(msg, decode(data))
    assert_same(msg, decode(data, type(msg)))
    assert_same(msg, decode(memoryview(data)))
    assert_same(msg, decode(bytearray(data)))


def test_one_of_each_covers_every_schema() -> None:
    assert {type(m) for m in EXAMPLES} == set(MESSAGE_TYPES)
    assert len({cls.SCHEMA for cls in MESSAGE_TYPES}) == len(MESSAGE_TYPES)
    assert all(cls.SCHEMA.startswith("travmap/") for cls in MESSAGE_TYPES)
    # Bumped on purpose: SegmentationRequest v2 adds the JPEG frame.
    assert {cls: cls.VERSION for cls in MESSAGE_TYPES if cls.VERSION != 1} == {
        SegmentationRequest: 2
    }


def test_segmentation_request_v1_is_still_read() -> None:
    """A v1 envelope (written by a build before the JPEG frame) decodes as a raw request."""
    img = _image()
    v1 = msgpack.packb(
        {
            "schema": "travmap/SegmentationRequest", "v": 1, "request_id": "old",
            "stamp_ns": 5, "prompts": ["grass"],
            "image": msgpack.unpackb(encode(img)),
        }
    )  # fmt: skip
    req = decode(v1, SegmentationRequest)
    assert req.jpeg is None
    assert req.image is not None
    assert_same(img, req.image)
    assert req.frame_size == (img.height, img.width)
    # v2 with a JPEG but no size is malformed, naming the field.
    bad = _repack(EXAMPLES[[type(m) for m in EXAMPLES].index(SegmentationRequest) + 1])
    obj = msgpack.unpackb(bad)
    obj["jpeg_size"] = None
    with pytest.raises(MalformedMessageError, match="jpeg_size"):
        decode(msgpack.packb(obj))


def test_segmentation_request_needs_exactly_one_frame() -> None:
    with pytest.raises(ValueError, match="exactly one of image"):
        SegmentationRequest(request_id="r", stamp_ns=0, prompts=("a",))
    with pytest.raises(ValueError, match="exactly one of image"):
        SegmentationRequest(
            request_id="r", stamp_ns=0, prompts=("a",), image=_image(), jpeg=b"x",
            jpeg_size=(1, 1),
        )  # fmt: skip
    with pytest.raises(ValueError, match="jpeg_size"):
        SegmentationRequest(request_id="r", stamp_ns=0, prompts=("a",), jpeg=b"x", jpeg_size=(0, 4))


wire_dtypes = st.sampled_from(sorted(WIRE_DTYPES, key=str))


@st.composite
def point_clouds(draw: st.DrawFn) -> PointCloud:
    n = draw(st.integers(0, 50))
    xyz = draw(hnp.arrays(np.float32, (n, 3)))
    names = draw(st.lists(st.text(min_size=1, max_size=8), max_size=3, unique=True))
    fields = {name: draw(hnp.arrays(draw(wire_dtypes), (n,))) for name in names}
    return PointCloud(stamp_ns=draw(st.integers(0, 2**63 - 1)), frame="f", xyz=xyz, fields=fields)


@settings(max_examples=60, suppress_health_check=[HealthCheck.too_slow])
@given(point_clouds())
def test_point_clouds_of_any_size_and_field_dtypes_round_trip(pc: PointCloud) -> None:
    assert_same(pc, decode(encode(pc), PointCloud))


@st.composite
def grid_maps(draw: st.DrawFn) -> GridMap:
    h, w = draw(st.integers(0, 9)), draw(st.integers(0, 9))
    spec = GridSpec(origin_x=0.0, origin_y=0.0, resolution=0.1, width=w, height=h)
    layers: dict[str, np.ndarray] = {}
    kinds: dict[str, str] = {}
    for i, kind in enumerate(draw(st.lists(st.sampled_from(sorted(LAYER_KINDS)), max_size=4))):
        dtype = draw(st.sampled_from(LAYER_KINDS[kind]))
        elements = st.integers(-1, 100) if kind == "occupancy" else None
        layers[f"l{i}"] = draw(hnp.arrays(dtype, (h, w), elements=elements))
        kinds[f"l{i}"] = kind
    return GridMap(stamp_ns=1, spec=spec, layers=layers, kinds=kinds)


@settings(max_examples=60, suppress_health_check=[HealthCheck.too_slow])
@given(grid_maps())
def test_grid_maps_of_any_shape_and_kind_round_trip(g: GridMap) -> None:
    assert_same(g, decode(encode(g), GridMap))


@settings(max_examples=60)
@given(hnp.arrays(np.bool_, hnp.array_shapes(min_dims=3, max_dims=3, min_side=0, max_side=13)))
def test_packed_masks_round_trip_for_sizes_not_multiple_of_8(masks: np.ndarray) -> None:
    k = masks.shape[0]
    res = SegmentationResult(
        request_id="r",
        stamp_ns=0,
        prompts=tuple(f"p{i}" for i in range(k)),
        masks=masks,
        confidences=np.linspace(0, 1, k, dtype=np.float32),
        latency_s=0.0,
    )
    data = encode(res)
    assert_same(res, decode(data, SegmentationResult))
    # bit-packed: the mask payload is ceil(K*H*W/8) bytes, not K*H*W
    assert len(data) < 200 + masks.size // 8 + k * 8


@given(
    st.dictionaries(st.text(max_size=5), st.integers(-(2**63), 2**63 - 1), max_size=4),
    st.dictionaries(st.text(max_size=5), st.floats(), max_size=4),
    st.dictionaries(
        st.text(max_size=5),
        st.none() | st.floats() | st.text(max_size=5) | st.integers(-(2**63), 2**64 - 1),
        max_size=4,
    ),
)
def test_health_and_explanations_with_any_values_round_trip(
    counters: dict[str, int], gauges: dict[str, float], fields: dict[str, Any]
) -> None:
    counters = {k or "_": v for k, v in counters.items()}
    gauges = {k or "_": v for k, v in gauges.items()}
    fields = {k or "_": v for k, v in fields.items()}
    h = Health(node="n", stamp_ns=0, status="error", counters=counters, gauges=gauges)
    assert_same(h, decode(encode(h), Health))
    c = CellExplanationMsg(fields=fields)
    assert_same(c, decode(encode(c), CellExplanationMsg))


def test_non_contiguous_arrays_and_numpy_scalars_encode() -> None:
    xyzi = RNG.standard_normal((20, 4)).astype(np.float32)
    pc = PointCloud(stamp_ns=1, frame="f", xyz=xyzi[:, :3], fields={"i": xyzi[:, 3]})
    assert not pc.xyz.flags.c_contiguous
    back = decode(encode(pc), PointCloud)
    np.testing.assert_array_equal(back.xyz, xyzi[:, :3])
    np.testing.assert_array_equal(back.fields["i"], xyzi[:, 3])
    h = Health(
        node="n",
        stamp_ns=0,
        status="ok",
        counters={"n": np.int64(3)},  # type: ignore[dict-item]
        gauges={"g": np.float64(0.5)},
    )  # type: ignore[dict-item]
    assert decode(encode(h), Health).counters == {"n": 3}


# --- golden bytes -----------------------------------------------------------------


def test_golden_bytes_of_a_one_point_cloud() -> None:
    """The v1 layout, byte by byte. If this fails, the wire format changed: bump VERSION."""
    pc = PointCloud(stamp_ns=7, frame="l", xyz=np.array([[1.0, 2.0, 3.0]], np.float32), fields={})
    golden = b"".join(
        [
            b"\x86",  # fixmap, 6 entries
            b"\xa6schema",  # fixstr(6)
            b"\xb2travmap/PointCloud",  # fixstr(18)
            b"\xa1v",
            b"\x01",  # positive fixint 1: version
            b"\xa8stamp_ns",
            b"\x07",  # positive fixint 7
            b"\xa5frame",
            b"\xa1l",  # fixstr(1) "l"
            b"\xa3xyz",
            b"\x83",  # fixmap, 3 entries: the array
            b"\xa5dtype",
            b"\xa3<f4",  # numpy dtype string, little-endian float32
            b"\xa5shape",
            b"\x92\x01\x03",  # fixarray(2): [1, 3]
            b"\xa4data",
            b"\xc4\x0c",  # bin8, 12 bytes
            struct.pack("<3f", 1.0, 2.0, 3.0),  # 00 00 80 3f | 00 00 00 40 | 00 00 40 40
            b"\xa6fields",
            b"\x80",  # fixmap, 0 entries
        ]
    )
    assert encode(pc) == golden
    assert_same(pc, decode(golden))


# --- zero copy --------------------------------------------------------------------


def test_large_arrays_decode_as_read_only_views_without_a_copy() -> None:
    n = 262_144  # one OS1-128 scan at 2048x10
    pc = PointCloud(
        stamp_ns=1,
        frame="os",
        xyz=RNG.standard_normal((n, 3)).astype(np.float32),
        fields={"intensity": RNG.random(n, dtype=np.float32)},
    )
    back = decode(memoryview(encode(pc)), PointCloud)
    for arr in (back.xyz, back.fields["intensity"]):
        assert not arr.flags.owndata
        assert not arr.flags.writeable
        # A view straight onto the bin object msgpack produced: numpy copied nothing.
        base = arr.base
        while isinstance(base, np.ndarray):
            base = base.base
        assert isinstance(base, bytes)
        assert len(base) == arr.nbytes
    np.testing.assert_array_equal(back.xyz, pc.xyz)


# --- versions and schemas ---------------------------------------------------------


def _repack(msg: Message, **changes: Any) -> bytes:
    obj = msgpack.unpackb(encode(msg))
    obj.update(changes)
    return msgpack.packb(obj)  # type: ignore[no-any-return]


@pytest.mark.parametrize("msg", EXAMPLES, ids=lambda m: type(m).__name__)
def test_a_newer_version_is_rejected_clearly(msg: Message) -> None:
    v = msg.VERSION
    with pytest.raises(
        UnsupportedVersionError, match=rf"{msg.SCHEMA} v{v + 1} is newer .*\(up to v{v}\)"
    ):
        decode(_repack(msg, v=v + 1))


def test_a_newer_nested_message_is_rejected_too() -> None:
    req = SegmentationRequest(request_id="r", stamp_ns=0, image=_image(), prompts=("a",))
    obj = msgpack.unpackb(encode(req))
    obj["image"]["v"] = 3
    with pytest.raises(UnsupportedVersionError, match=r"field 'image'.*travmap/Image v3"):
        decode(msgpack.packb(obj))


@pytest.mark.parametrize("v", [0, -1, "1", None, True, 1.0])
def test_a_bad_version_field_is_malformed(v: object) -> None:
    with pytest.raises(MalformedMessageError, match="version"):
        decode(_repack(CellQuery(x=0, y=0), v=v))


def test_unknown_and_unexpected_schemas() -> None:
    with pytest.raises(UnknownSchemaError, match=r"'travmap/Teleport'.*knows: .*travmap/GridMap"):
        decode(_repack(CellQuery(x=0, y=0), schema="travmap/Teleport"))
    with pytest.raises(
        UnexpectedSchemaError, match="expected travmap/GridMap, got travmap/CellQuery"
    ):
        decode(encode(CellQuery(x=0, y=0)), GridMap)
    with pytest.raises(TypeError, match="expect must be a travmap message type"):
        decode(encode(CellQuery(x=0, y=0)), dict)  # type: ignore[type-var]


def test_extra_fields_are_ignored() -> None:
    q = CellQuery(x=1.0, y=2.0)
    assert decode(_repack(q, note="from a newer minor writer"), CellQuery) == q


# --- malformed input --------------------------------------------------------------


def _pc_obj() -> dict[str, Any]:
    pc = PointCloud(stamp_ns=1, frame="f", xyz=np.zeros((4, 3), np.float32), fields={})
    obj: dict[str, Any] = msgpack.unpackb(encode(pc))
    return obj


@pytest.mark.parametrize(
    ("mutate", "match"),
    [
        (
            lambda o: o["xyz"].update(data=o["xyz"]["data"][:-4]),
            r"field 'xyz'.*needs 48 bytes, got 44",
        ),
        (lambda o: o["xyz"].update(data=o["xyz"]["data"] + b"\0"), r"needs 48 bytes, got 49"),
        (lambda o: o["xyz"].update(shape=[4, 3, -1]), r"'shape' must be a list"),
        (lambda o: o["xyz"].update(shape="4x3"), r"'shape' must be a list"),
        (lambda o: o["xyz"].update(dtype="|O"), r"dtype '\|O' is not a wire dtype"),
        (lambda o: o["xyz"].update(dtype=">f4"), r"dtype '>f4' is not a wire dtype"),
        (lambda o: o["xyz"].update(dtype="<f8", shape=[2, 3]), r"PointCloud\.xyz: dtype"),
        (lambda o: o["xyz"].update(shape=[3, 4]), r"PointCloud\.xyz: shape must be \(\*, 3\)"),
        (lambda o: o["xyz"].update(data="text"), r"'data' must be bin"),
        (lambda o: o.update(xyz=[0.0, 1.0]), r"field 'xyz': expected an array map"),
        (lambda o: o.pop("frame"), r"missing field 'frame'"),
        (lambda o: o.update(frame=b"bytes"), r"PointCloud\.frame: expected a str"),
        (lambda o: o.update(stamp_ns=-5), r"PointCloud\.stamp_ns"),
        (lambda o: o.update(fields=[]), r"field 'fields' must be a map"),
        (lambda o: o.pop("schema"), r"no 'schema' string"),
    ],
)
def test_malformed_point_clouds_name_what_is_wrong(mutate: Any, match: str) -> None:
    obj = _pc_obj()
    mutate(obj)
    with pytest.raises(MalformedMessageError, match=match):
        decode(msgpack.packb(obj))


@pytest.mark.parametrize(
    "data",
    [b"", b"\xc1", b"\x92\x01", b"\x81\x80\x01", b"\xd9\x02\xff\xfe", b"\x80\x00", b"\xd4\x05\x00"],
    ids=["empty", "reserved", "truncated", "map-key", "bad-utf8", "extra-data", "ext"],
)
def test_garbage_is_malformed(data: bytes) -> None:
    with pytest.raises(MalformedMessageError):
        decode(data)


def test_none_payload_is_malformed_not_a_type_error() -> None:
    with pytest.raises(MalformedMessageError, match="expected message bytes, got NoneType"):
        decode(None)  # type: ignore[call-overload]


@pytest.mark.parametrize("width", [math.inf, math.nan, "wide", None])
def test_a_bad_grid_spec_is_malformed(width: object) -> None:
    g = next(m for m in EXAMPLES if isinstance(m, GridMap))
    obj = msgpack.unpackb(encode(g))
    obj["spec"]["width"] = width
    with pytest.raises(MalformedMessageError, match="travmap/GridMap v1"):
        decode(msgpack.packb(obj))


def test_packed_masks_of_the_wrong_length_are_malformed() -> None:
    res = next(m for m in EXAMPLES if isinstance(m, SegmentationResult))
    obj = msgpack.unpackb(encode(res))
    obj["masks"]["bits"] = obj["masks"]["bits"][:-1]
    with pytest.raises(MalformedMessageError, match=r"field 'masks'.*need 12 packed bytes, got 11"):
        decode(msgpack.packb(obj))


@settings(max_examples=300)
@given(st.binary(max_size=200))
@example(b"\x86\xa6schema\xb2travmap/PointCloud")
def test_random_bytes_raise_only_schema_errors(data: bytes) -> None:
    try:
        msg = decode(data)
    except SchemaError:
        return
    assert isinstance(msg, MESSAGE_TYPES)  # not reachable from random bytes in practice


msgpack_values = st.recursive(
    st.none()
    | st.booleans()
    | st.integers(-(2**63), 2**64 - 1)
    | st.floats()
    | st.text(max_size=10)
    | st.binary(max_size=10),
    lambda children: (
        st.lists(children, max_size=4) | st.dictionaries(st.text(max_size=8), children, max_size=4)
    ),
    max_leaves=20,
)


@settings(max_examples=200)
@given(msgpack_values, st.sampled_from([cls.SCHEMA for cls in MESSAGE_TYPES] + [None]))
def test_valid_msgpack_of_the_wrong_shape_raises_only_schema_errors(
    value: Any, schema: str | None
) -> None:
    if schema is not None and isinstance(value, dict):
        value = {**value, "schema": schema, "v": 1}
    try:
        msg = decode(msgpack.packb(value))
    except SchemaError:
        return
    # Only a message that really is valid gets through (e.g. an empty CellExplanation).
    assert isinstance(msg, MESSAGE_TYPES)
    assert_same(msg, decode(encode(msg)))


@settings(max_examples=150, suppress_health_check=[HealthCheck.too_slow])
@given(
    st.sampled_from(range(len(EXAMPLES))),
    st.lists(st.tuples(st.integers(0, 10_000), st.integers(0, 255)), min_size=1, max_size=4),
    st.integers(0, 10_000),
)
def test_corrupted_and_truncated_messages_raise_only_schema_errors(
    which: int, flips: list[tuple[int, int]], cut: int
) -> None:
    data = bytearray(encode(EXAMPLES[which]))
    for pos, value in flips:
        data[pos % len(data)] = value
    del data[len(data) - cut % len(data) :]
    try:
        msg = decode(bytes(data))
    except SchemaError:
        return
    assert isinstance(msg, MESSAGE_TYPES)  # a flip inside array data is still a valid message


def test_peek_header_reads_the_stamp_without_the_payload() -> None:
    from schemas.codec import peek_header
    from schemas.messages import Health, PointCloud

    cloud = PointCloud(stamp_ns=42, frame="lidar", xyz=np.zeros((1000, 3), np.float32), fields={})
    assert peek_header(encode(cloud)) == ("travmap/PointCloud", 1, 42)
    h = Health(node="n", stamp_ns=7, status="ok", counters={}, gauges={})
    assert peek_header(encode(h)) == ("travmap/Health", 1, 7)
    with pytest.raises(MalformedMessageError):
        peek_header(b"\x00\x01garbage")
    with pytest.raises(MalformedMessageError):
        peek_header(msgpack.packb({"a": 1}))
