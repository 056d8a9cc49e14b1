"""Fuzzing every decoder of untrusted input with hypothesis.

Each decoder may refuse its input only with its own error type, naming what
was wrong; nothing else may escape (a KeyError, an IndexError, a numpy or
msgpack exception would stop a pipeline). Decoders covered: our msgpack
schemas (random bytes, mutated real messages, random msgpack structures),
segmentation replies checked at the seam, VLM replies, scene files and
config files. ROS CDR ingestion is fuzzed beside its converters.

``make test`` runs ``TRAVMAP_FUZZ_EXAMPLES`` examples per test (default 500)
from a seed that changes with each commit (the low bits of ``git HEAD``), so
successive CI runs explore new inputs rather than the same fixed 2,000 each
time; the seed is in pytest's header (``fuzz seed: N``) and
``TRAVMAP_FUZZ_SEED=N`` replays that run's examples exactly. ``make fuzz``
runs the long profile (100,000 each).
"""

from __future__ import annotations

import json
import os
import subprocess
from collections.abc import Callable
from pathlib import Path
from typing import Any

import msgpack
import numpy as np
import pytest
from hypothesis import HealthCheck, given, seed, settings
from hypothesis import strategies as st

from schemas.codec import decode, encode
from schemas.errors import SchemaError
from schemas.grid import GridSpec
from schemas.limits import MessageLimits, check
from schemas.messages import (
    CameraInfo,
    CellQuery,
    DepthImage,
    GridMap,
    Health,
    Image,
    MaterialEstimate,
    MaterialInfo,
    PointCloud,
    SegmentationRequest,
    SegmentationResult,
    Transform,
)
from service.runtime.config import ConfigError, load_config
from workers.perception.errors import VLMResponseError
from workers.perception.openai_vlm import parse_materials
from workers.perception.protocols import SegmentationOutput
from workers.perception.validate import SegmentationReplyError, check_segmentation
from workers.sim.scene import SceneError, parse_scene

EXAMPLES = int(os.environ.get("TRAVMAP_FUZZ_EXAMPLES", "500"))


def fuzz_seed() -> int:
    """TRAVMAP_FUZZ_SEED, else the commit's (48 low bits of HEAD), else 0 (no git)."""
    if "TRAVMAP_FUZZ_SEED" in os.environ:
        return int(os.environ["TRAVMAP_FUZZ_SEED"])
    try:
        head = subprocess.run(
            ["git", "rev-parse", "HEAD"], cwd=Path(__file__).parent, capture_output=True,
            text=True, timeout=10, check=True,
        ).stdout.strip()  # fmt: skip
        return int(head[-12:], 16)
    except (OSError, ValueError, subprocess.SubprocessError):
        return 0


FUZZ_SEED = fuzz_seed()
FUZZ_SETTINGS = settings(
    max_examples=EXAMPLES,
    deadline=None,
    database=None,
    suppress_health_check=[HealthCheck.too_slow, HealthCheck.function_scoped_fixture],
)


def FUZZ(test: Callable[..., None]) -> Callable[..., None]:
    """The fuzz profile: :data:`EXAMPLES` examples from :data:`FUZZ_SEED` (reproducible)."""
    return seed(FUZZ_SEED)(FUZZ_SETTINGS(test))


_IMG = np.zeros((4, 5, 3), np.uint8)
SAMPLES = [
    PointCloud(stamp_ns=1, frame="lidar", xyz=np.ones((7, 3), np.float32), fields={}),
    Image(stamp_ns=2, frame="cam", encoding="rgb8", data=_IMG),
    DepthImage(stamp_ns=3, frame="cam", data=np.ones((4, 5), np.uint16), scale=0.001),
    CameraInfo(stamp_ns=4, frame="cam", width=5, height=4, K=np.eye(3), D=np.zeros(0)),
    Transform(stamp_ns=5, parent="map", child="base_link", matrix=np.eye(4)),
    GridMap(
        stamp_ns=6,
        spec=GridSpec(resolution=0.25, origin_x=0.0, origin_y=0.0, width=3, height=2),
        layers={"occupancy": np.zeros((2, 3), np.int8)},
        kinds={"occupancy": "occupancy"},
        window=(0, 2, 0, 3),
    ),
    MaterialEstimate(
        stamp_ns=7, source="m", latency_s=1.0, materials=(MaterialInfo(name="snow", mu=0.2),)
    ),
    SegmentationRequest(request_id="r", stamp_ns=8, image=Image(
        stamp_ns=8, frame="cam", encoding="rgb8", data=_IMG), prompts=("snow",)),
    SegmentationResult(
        request_id="r", stamp_ns=8, prompts=("snow",), latency_s=0.1,
        masks=np.zeros((1, 4, 5), bool), confidences=np.array([0.5], np.float32),
    ),
    Health(node="n", stamp_ns=9, status="ok", counters={"a": 1}, gauges={"b": 0.5}),
    CellQuery(x=1.0, y=2.0),
]  # fmt: skip
WIRE = [encode(m) for m in SAMPLES]


def _decodes_or_refuses(data: bytes, expect: Any = None) -> None:
    try:
        msg = decode(data, expect)
    except SchemaError as exc:
        assert str(exc), "an error must say what was wrong"
        return
    check(msg, MessageLimits())  # a decoded message is a valid one: limits apply cleanly


@FUZZ
@given(st.binary(max_size=512))
def test_random_bytes_are_refused_with_a_schema_error(data: bytes) -> None:
    _decodes_or_refuses(data)


@FUZZ
@given(
    st.sampled_from(range(len(WIRE))),
    st.lists(st.tuples(st.integers(0, 10_000), st.integers(0, 255)), min_size=1, max_size=8),
    st.integers(0, 10_000),
)
def test_mutated_real_messages_are_refused_or_valid(
    which: int, flips: list[tuple[int, int]], cut: int
) -> None:
    data = bytearray(WIRE[which])
    for pos, value in flips:
        data[pos % len(data)] = value
    _decodes_or_refuses(bytes(data[: max(1, len(data) - cut % len(data))]))
    _decodes_or_refuses(bytes(data), type(SAMPLES[which]))


_scalars = st.one_of(
    st.none(), st.booleans(), st.integers(-(2**63), 2**64 - 1), st.floats(),
    st.text(max_size=8), st.binary(max_size=16),
)  # fmt: skip
_values = st.recursive(
    _scalars,
    lambda inner: (
        st.lists(inner, max_size=4) | st.dictionaries(st.text(max_size=8), inner, max_size=4)
    ),
    max_leaves=8,
)
_fields = st.sampled_from(
    ["stamp_ns", "frame", "xyz", "fields", "data", "dtype", "shape", "encoding", "seq", "scale",
     "width", "height", "K", "D", "distortion_model", "parent", "child", "matrix", "spec",
     "window", "kinds", "layers", "materials", "name", "mu", "request_id", "prompts", "image",
     "masks", "bits", "confidences", "latency_s", "node", "status", "counters", "gauges", "x", "y"]
)  # fmt: skip


@FUZZ
@given(
    st.sampled_from(range(len(SAMPLES))),
    st.dictionaries(_fields, _values, max_size=6),
    st.sampled_from([1, 1, 1, 2, 0, -1]),
)
def test_envelopes_with_hostile_fields_are_refused_or_valid(
    which: int, override: dict[str, Any], version: int
) -> None:
    obj = msgpack.unpackb(WIRE[which], raw=False)
    obj.update(override)
    obj["v"] = version
    _decodes_or_refuses(msgpack.packb(obj, use_bin_type=True))


@FUZZ
@given(
    st.lists(st.text(max_size=6), max_size=4),
    st.integers(0, 4),
    st.integers(1, 6),
    st.integers(1, 6),
    st.lists(st.floats(width=32), max_size=5),
)
def test_segmentation_replies_are_checked_at_the_seam(
    prompts: list[str], k: int, h: int, w: int, conf: list[float]
) -> None:
    sent = ["snow", "wood"]
    res = None
    try:
        res = SegmentationResult(
            request_id="r", stamp_ns=1, prompts=tuple(prompts), latency_s=0.0,
            masks=np.zeros((k, h, w), bool), confidences=np.asarray(conf, np.float32),
        )  # fmt: skip
        res = decode(encode(res), SegmentationResult)
        out = SegmentationOutput(
            prompts=res.prompts, masks=res.masks,
            confidences=np.asarray(res.confidences, np.float32), latency_s=0.0,
        )  # fmt: skip
    except (ValueError, TypeError):
        return  # refused at construction or decoding, naming the field
    try:
        check_segmentation(out, sent, (3, 4))
    except SegmentationReplyError:
        return
    assert list(out.prompts) == sent
    assert out.masks.shape == (2, 3, 4)


_json_values = st.recursive(
    st.none() | st.booleans() | st.integers() | st.floats() | st.text(max_size=12),
    lambda inner: (
        st.lists(inner, max_size=4) | st.dictionaries(st.text(max_size=10), inner, max_size=4)
    ),
    max_leaves=8,
)
_material = st.fixed_dictionaries(
    {"name": st.one_of(st.text(max_size=40), _json_values)},
    optional={"mu": _json_values | st.floats(-1, 3), "confidence": _json_values},
)


@FUZZ
@given(
    st.one_of(
        st.text(max_size=200),
        st.builds(lambda m: json.dumps({"materials": m}), st.lists(_material, max_size=5)),
        st.builds(json.dumps, _json_values),
        st.builds(lambda m: "```json\n" + json.dumps({"materials": m}) + "\n```",
                  st.lists(_material, max_size=3)),
    )
)  # fmt: skip
def test_vlm_replies_are_refused_with_a_response_error(content: str) -> None:
    try:
        guesses = parse_materials(content, max_materials=3, mu_max=1.5)
    except VLMResponseError as exc:
        assert str(exc)
        return
    assert 1 <= len(guesses) <= 3
    for g in guesses:
        assert g.name.strip()
        assert 0.0 <= g.mu <= 1.5


_scene_keys = st.sampled_from(
    ["name", "resolution", "bounds", "ground", "materials", "ramps", "trajectory", "center",
     "length", "width", "yaw_deg", "slope_deg", "material", "friction", "color", "aliases",
     "speed", "sensor_height", "waypoints"]
)  # fmt: skip


def _valid_scene() -> dict[str, Any]:
    return {
        "name": "fuzz", "resolution": 0.25, "bounds": [[-1.0, -3.0], [11.0, 5.0]],
        "ground": {"material": "concrete"},
        "materials": {"concrete": {"friction": 0.75, "color": [128, 128, 128]}},
        "ramps": [{"center": [5.0, 2.0], "length": 3.0, "width": 1.5, "yaw_deg": 0.0,
                   "slope_deg": 16.15, "material": "concrete"}],
        "trajectory": {"speed": 0.5, "sensor_height": 0.8, "waypoints": [[0.0, 0.0], [9.0, 0.0]]},
    }  # fmt: skip


@FUZZ
@given(
    st.lists(
        st.tuples(st.sampled_from(["", "ground", "ramps.0", "trajectory", "materials.concrete"]),
                  _scene_keys, _json_values),
        max_size=4,
    ),
    _json_values,
)  # fmt: skip
def test_scene_files_are_refused_with_a_scene_error(edits: list[Any], whole: Any) -> None:
    for data in (whole, _valid_scene()):
        for where, key, value in edits if data is not whole else []:
            node: Any = data
            for part in filter(None, where.split(".")):
                # An earlier edit may have replaced this container: then edit where it ends.
                if isinstance(node, list) and part.isdigit() and int(part) < len(node):
                    node = node[int(part)]
                elif isinstance(node, dict) and part in node:
                    node = node[part]
            if isinstance(node, dict):
                node[key] = value
        try:
            parse_scene(data)
        except SceneError as exc:
            assert str(exc)


_config_keys = st.sampled_from(
    ["resolution", "tile_cells", "max_extent_m", "frame", "alpha_max_rad", "mu_max", "d_max",
     "mu_default", "path", "continuity", "base_url", "timeout_s", "robot", "mode", "listen",
     "max_points", "unknown_field"]
)  # fmt: skip
_toml_scalars = st.one_of(
    st.booleans(), st.integers(-(2**40), 2**40), st.floats(allow_nan=False, allow_infinity=False),
    st.text(alphabet=st.characters(codec="ascii", exclude_characters='"\\\n\r'), max_size=12),
)  # fmt: skip


def _toml(value: Any) -> str:
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, str):
        return json.dumps(value)
    if isinstance(value, list):
        return "[" + ", ".join(_toml(v) for v in value) + "]"
    return repr(value)


@FUZZ
@given(
    st.dictionaries(
        st.sampled_from(["grid", "geometry", "friction", "trav", "cache", "vlm", "bus",
                         "service", "limits", "nope"]),
        st.dictionaries(_config_keys, _toml_scalars | st.lists(_toml_scalars, max_size=3),
                        max_size=3),
        max_size=3,
    ),
    st.binary(max_size=64),
)  # fmt: skip
def test_config_files_are_refused_with_a_config_error(
    tmp_path_factory: pytest.TempPathFactory, sections: dict[str, Any], junk: bytes
) -> None:
    d = tmp_path_factory.mktemp("cfg", numbered=True)
    text = "\n".join(
        f"[{name}]\n" + "".join(f"{k} = {_toml(v)}\n" for k, v in values.items())
        for name, values in sections.items()
    )
    for path, content in ((d / "a.toml", text.encode()), (d / "b.toml", junk)):
        path.write_bytes(content)
        try:
            load_config(path, environ={})
        except ConfigError as exc:
            assert str(exc)


def test_a_config_path_that_is_no_file_is_a_config_error(tmp_path: Path) -> None:
    with pytest.raises(ConfigError, match="config file"):
        load_config(tmp_path, environ={})


# --- truncated or damaged MCAP (service/ros2/mcap_recover.py, the mcap package's reader) -----


def _small_mcap_bytes(compression: str) -> bytes:
    import io

    from mcap.writer import CompressionType, Writer

    buf = io.BytesIO()
    w = Writer(buf, chunk_size=300, compression=CompressionType[compression])
    w.start(profile="ros2", library="fuzz")
    sid = w.register_schema("std_msgs/msg/String", "ros2msg", b"string data")
    cid = w.register_channel("/a", "cdr", sid)
    for i in range(12):
        w.add_message(cid, log_time=i, data=b"\x00\x01\x00\x00" + bytes(8 + i), publish_time=i)
    w.finish()
    return buf.getvalue()


_MCAPS = {c: _small_mcap_bytes(c) for c in ("NONE", "ZSTD", "LZ4")}


@seed(FUZZ_SEED)
@settings(FUZZ_SETTINGS, max_examples=max(50, EXAMPLES // 10))  # each writes a file
@given(
    compression=st.sampled_from(sorted(_MCAPS)),
    edits=st.lists(st.tuples(st.integers(0, 10_000), st.integers(0, 255)), max_size=4),
    cut=st.integers(0, 10_000),
)
def test_damaged_mcap_is_read_up_to_the_damage(
    tmp_path_factory: pytest.TempPathFactory,
    compression: str,
    edits: list[tuple[int, int]],
    cut: int,
) -> None:
    from service.ros2.mcap_recover import RecoveredMcap, TruncatedMcapError

    data = bytearray(_MCAPS[compression])
    for pos, value in edits:
        data[pos % len(data)] = value
    path = tmp_path_factory.mktemp("mcap") / "x.mcap"
    path.write_bytes(bytes(data[: cut % (len(data) + 1)]))
    try:
        rec = RecoveredMcap(path)
    except ValueError as exc:
        assert "MCAP" in str(exc)  # bad magic: said so
        return
    try:
        n = sum(1 for _ in rec.messages())
    except TruncatedMcapError as exc:
        assert "at byte" in str(exc)
        return
    assert n == rec.messages_before_cut
