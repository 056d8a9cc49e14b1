"""Message construction: valid values are kept, bad ones raise naming the field."""

from __future__ import annotations

import math
from typing import Any

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from schemas.grid import GridSpec
from schemas.messages import (
    CameraInfo,
    CellExplanationMsg,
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
    matrix_to_quaternion,
    quaternion_to_matrix,
)

SPEC = GridSpec(origin_x=-2.0, origin_y=-1.0, resolution=0.5, width=4, height=3)


def _rgb(h: int = 4, w: int = 5) -> np.ndarray:
    return np.zeros((h, w, 3), np.uint8)


# --- PointCloud / Image / DepthImage / CameraInfo ---------------------------------


def test_point_cloud_keeps_the_arrays_without_copying() -> None:
    xyz = np.ones((7, 3), np.float32)
    ring = np.arange(7, dtype=np.uint16)
    stamp: Any = np.int64(5)
    pc = PointCloud(stamp_ns=stamp, frame="os_sensor", xyz=xyz, fields={"ring": ring})
    assert pc.xyz is xyz
    assert pc.fields["ring"] is ring
    assert len(pc) == 7
    assert type(pc.stamp_ns) is int  # numpy scalars are normalised: msgpack needs ints


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"xyz": np.ones((3, 3), np.float64)}, r"PointCloud\.xyz: dtype"),
        ({"xyz": np.ones((3, 2), np.float32)}, r"PointCloud\.xyz: shape must be \(\*, 3\)"),
        ({"xyz": [[0.0, 0.0, 0.0]]}, r"PointCloud\.xyz: expected a numpy array"),
        ({"fields": {"i": np.ones(2, np.float32)}}, r"PointCloud\.fields\['i'\]: shape"),
        ({"fields": {"i": np.ones(3, np.complex64)}}, r"PointCloud\.fields\['i'\]: dtype"),
        ({"stamp_ns": -1}, r"PointCloud\.stamp_ns"),
        ({"stamp_ns": True}, r"PointCloud\.stamp_ns: expected an int"),
        ({"frame": ""}, r"PointCloud\.frame: must not be empty"),
    ],
)
def test_point_cloud_rejects_bad_fields(kwargs: dict[str, Any], match: str) -> None:
    base: dict[str, Any] = {
        "stamp_ns": 1,
        "frame": "lidar",
        "xyz": np.zeros((3, 3), np.float32),
        "fields": {},
    }
    with pytest.raises((ValueError, TypeError), match=match):
        PointCloud(**(base | kwargs))


def test_image_shape_follows_the_encoding() -> None:
    assert (
        Image(stamp_ns=0, frame="cam", encoding="mono8", data=np.zeros((2, 3), np.uint8)).width == 3
    )
    assert Image(stamp_ns=0, frame="cam", encoding="bgr8", data=_rgb(2, 3)).height == 2
    with pytest.raises(ValueError, match=r"Image\.data \(mono8\): shape must be \(\*, \*\)"):
        Image(stamp_ns=0, frame="cam", encoding="mono8", data=_rgb())
    with pytest.raises(ValueError, match=r"Image\.data \(rgb8\): shape must be \(\*, \*, 3\)"):
        Image(stamp_ns=0, frame="cam", encoding="rgb8", data=np.zeros((2, 3, 4), np.uint8))
    with pytest.raises(ValueError, match=r"Image\.encoding"):
        Image(stamp_ns=0, frame="cam", encoding="yuv422", data=_rgb())  # type: ignore[arg-type]
    with pytest.raises(ValueError, match=r"Image\.data \(rgb8\): dtype"):
        Image(stamp_ns=0, frame="cam", encoding="rgb8", data=_rgb().astype(np.float32))


def test_depth_metres_scales_uint16_and_marks_no_return_as_nan() -> None:
    raw = np.array([[0, 1000], [2500, 65535]], np.uint16)
    d = DepthImage(stamp_ns=0, frame="cam", data=raw, scale=0.001)
    m = d.metres()
    assert m.dtype == np.float32
    assert math.isnan(m[0, 0])
    np.testing.assert_allclose(m[0, 1:], [1.0])
    np.testing.assert_allclose(m[1], [2.5, 65.535], rtol=1e-6)
    f = np.array([[1.5, np.nan]], np.float32)
    assert DepthImage(stamp_ns=0, frame="cam", data=f).metres() is f


def test_depth_scale_must_match_the_dtype() -> None:
    u16 = np.zeros((2, 2), np.uint16)
    with pytest.raises(ValueError, match=r"DepthImage\.scale: required for uint16"):
        DepthImage(stamp_ns=0, frame="cam", data=u16)
    with pytest.raises(ValueError, match=r"DepthImage\.scale: must be > 0"):
        DepthImage(stamp_ns=0, frame="cam", data=u16, scale=0.0)
    with pytest.raises(ValueError, match=r"DepthImage\.scale: must be None for float32"):
        DepthImage(stamp_ns=0, frame="cam", data=np.zeros((2, 2), np.float32), scale=0.001)
    with pytest.raises(ValueError, match=r"DepthImage\.data: dtype"):
        DepthImage(stamp_ns=0, frame="cam", data=np.zeros((2, 2), np.float64))  # type: ignore[arg-type]


def test_camera_info_checks_k_and_the_distortion_length() -> None:
    K = np.array([[600.0, 0, 424], [0, 600.0, 240], [0, 0, 1]])
    ok = CameraInfo(
        stamp_ns=0,
        frame="cam",
        width=848,
        height=480,
        K=K,
        distortion_model="plumb_bob",
        D=np.zeros(5),
    )
    assert ok.width == 848
    with pytest.raises(ValueError, match=r"CameraInfo\.D \(plumb_bob\): shape must be \(5\)"):
        CameraInfo(
            stamp_ns=0,
            frame="cam",
            width=848,
            height=480,
            K=K,
            distortion_model="plumb_bob",
            D=np.zeros(4),
        )
    with pytest.raises(ValueError, match=r"CameraInfo\.K: must be finite with fx, fy > 0"):
        CameraInfo(stamp_ns=0, frame="cam", width=848, height=480, K=K * -1, D=np.zeros(0))
    with pytest.raises(ValueError, match=r"CameraInfo\.width"):
        CameraInfo(stamp_ns=0, frame="cam", width=0, height=480, K=K, D=np.zeros(0))
    with pytest.raises(ValueError, match=r"CameraInfo\.distortion_model"):
        CameraInfo(
            stamp_ns=0,
            frame="cam",
            width=8,
            height=4,
            K=K,
            distortion_model="fisheye",  # type: ignore[arg-type]
            D=np.zeros(4),
        )


# --- Transform --------------------------------------------------------------------

unit_quaternions = (
    st.tuples(*[st.floats(-1.0, 1.0, allow_nan=False)] * 4)
    .map(np.array)
    .filter(lambda q: np.linalg.norm(q) > 1e-3)
    .map(lambda q: q / np.linalg.norm(q))
)


@given(unit_quaternions)
def test_quaternion_round_trip_matches_up_to_sign(q: np.ndarray) -> None:
    r = quaternion_to_matrix(q)
    np.testing.assert_allclose(r @ r.T, np.eye(3), atol=1e-12)
    assert np.linalg.det(r) == pytest.approx(1.0)
    back = matrix_to_quaternion(r)
    assert back[3] >= 0
    assert min(np.abs(back - q).max(), np.abs(back + q).max()) < 1e-9


def test_quaternion_of_known_rotations() -> None:
    # 90 degrees about z: x -> y
    t = Transform.from_translation_quaternion(
        stamp_ns=0,
        parent="map",
        child="base",
        translation=(1.0, 2.0, 3.0),
        quaternion_xyzw=(0.0, 0.0, math.sin(math.pi / 4), math.cos(math.pi / 4)),
    )
    np.testing.assert_allclose(t.matrix @ [1.0, 0.0, 0.0, 1.0], [1.0, 3.0, 3.0, 1.0], atol=1e-12)
    np.testing.assert_allclose(t.translation, [1.0, 2.0, 3.0])
    # 180 degrees about x: trace -1, the case Shepperd's method exists for
    r = np.diag([1.0, -1.0, -1.0])
    np.testing.assert_allclose(np.abs(matrix_to_quaternion(r)), [1.0, 0.0, 0.0, 0.0], atol=1e-12)
    # the quaternion is normalised on the way in
    t2 = Transform.from_translation_quaternion(
        stamp_ns=0,
        parent="map",
        child="base",
        translation=(0, 0, 0),
        quaternion_xyzw=(0, 0, 0, 2.0),
    )
    np.testing.assert_allclose(t2.matrix, np.eye(4))


def test_transform_rejects_non_rigid_matrices() -> None:
    m = np.eye(4)
    m[0, 0] = 1.1
    with pytest.raises(ValueError, match=r"Transform\.matrix: rotation must be orthonormal"):
        Transform(stamp_ns=0, parent="map", child="base", matrix=m)
    mirror = np.diag([1.0, 1.0, -1.0, 1.0])
    with pytest.raises(ValueError, match="det"):
        Transform(stamp_ns=0, parent="map", child="base", matrix=mirror)
    proj = np.eye(4)
    proj[3, 0] = 0.5
    with pytest.raises(ValueError, match=r"last row \[0, 0, 0, 1\]"):
        Transform(stamp_ns=0, parent="map", child="base", matrix=proj)
    with pytest.raises(ValueError, match="quaternion_xyzw"):
        Transform.from_translation_quaternion(
            stamp_ns=0, parent="map", child="b", translation=(0, 0, 0), quaternion_xyzw=(0, 0, 0, 0)
        )
    with pytest.raises(ValueError, match=r"Transform\.child"):
        Transform(stamp_ns=0, parent="map", child="", matrix=np.eye(4))


# --- GridMap ----------------------------------------------------------------------


def _layers() -> tuple[dict[str, np.ndarray], dict[str, str]]:
    occ = np.full(SPEC.shape, -1, np.int8)
    occ[0, 0] = 100
    alpha = np.full(SPEC.shape, np.nan, np.float32)
    return {"trav": occ, "alpha": alpha}, {"trav": "occupancy", "alpha": "angle_rad"}


def test_grid_map_accepts_matching_layers_and_a_window() -> None:
    layers, kinds = _layers()
    g = GridMap(stamp_ns=1, spec=SPEC, layers=layers, kinds=kinds, seq=3, window=[0, 2, 1, 4])  # type: ignore[arg-type]
    assert g.window == (0, 2, 1, 4)  # lists from msgpack become tuples


@pytest.mark.parametrize(
    ("change", "match"),
    [
        (
            lambda ly, k: ly.update(alpha=np.zeros((4, 3), np.float32)),
            r"alpha.*shape must be \(3, 4\)",
        ),
        (
            lambda ly, k: ly.update(trav=np.zeros(SPEC.shape, np.uint8)),
            r"trav.*\(occupancy\): dtype",
        ),
        (lambda ly, k: ly["trav"].__setitem__((1, 1), 101), r"values must be -1 or 0\.\.100"),
        (lambda ly, k: k.update(alpha="degrees"), r"kinds\['alpha'\]: must be one of"),
        (lambda ly, k: k.pop("alpha"), r"must name the kind of every layer"),
    ],
)
def test_grid_map_rejects_inconsistent_layers(change: Any, match: str) -> None:
    layers, kinds = _layers()
    change(layers, kinds)
    with pytest.raises(ValueError, match=match):
        GridMap(stamp_ns=1, spec=SPEC, layers=layers, kinds=kinds)


@pytest.mark.parametrize("window", [(0, 4, 0, 1), (2, 1, 0, 1), (0, 1, -1, 2), (0, 1, 2)])
def test_grid_map_window_must_lie_inside_the_grid(window: tuple[int, ...]) -> None:
    layers, kinds = _layers()
    with pytest.raises(ValueError, match=r"GridMap\.window"):
        GridMap(stamp_ns=1, spec=SPEC, layers=layers, kinds=kinds, window=window)  # type: ignore[arg-type]


# --- perception and service messages ----------------------------------------------


def test_material_messages_validate_ranges() -> None:
    est = MaterialEstimate(
        stamp_ns=1,
        materials=[MaterialInfo(name="grass", mu=0.35)],  # type: ignore[arg-type]
        source="gpt-4.1-mini",
        latency_s=3.2,
    )
    assert est.materials == (MaterialInfo(name="grass", mu=0.35, confidence=None),)
    with pytest.raises(ValueError, match=r"MaterialInfo\.mu"):
        MaterialInfo(name="ice", mu=-0.1)
    with pytest.raises(ValueError, match=r"MaterialInfo\.confidence"):
        MaterialInfo(name="ice", mu=0.1, confidence=1.5)
    with pytest.raises(ValueError, match=r"MaterialInfo\.mu"):
        MaterialInfo(name="ice", mu=float("nan"))
    with pytest.raises(ValueError, match=r"MaterialEstimate\.latency_s"):
        MaterialEstimate(stamp_ns=1, materials=(), source="m", latency_s=-1.0)
    with pytest.raises(TypeError, match=r"MaterialEstimate\.materials"):
        MaterialEstimate(stamp_ns=1, materials=({"name": "x"},), source="m", latency_s=0.0)  # type: ignore[arg-type]


def test_segmentation_messages_tie_masks_to_prompts() -> None:
    img = Image(stamp_ns=0, frame="cam", encoding="rgb8", data=_rgb())
    req = SegmentationRequest(request_id="r1", stamp_ns=0, image=img, prompts=["grass", "road"])  # type: ignore[arg-type]
    assert req.prompts == ("grass", "road")
    with pytest.raises(ValueError, match=r"SegmentationRequest\.prompts: at least one"):
        SegmentationRequest(request_id="r1", stamp_ns=0, image=img, prompts=())
    with pytest.raises(ValueError, match=r"SegmentationRequest\.prompts\[1\]: must not be empty"):
        SegmentationRequest(request_id="r1", stamp_ns=0, image=img, prompts=("a", ""))
    masks = np.zeros((2, 4, 5), bool)
    conf = np.array([0.9, 0.1], np.float32)
    SegmentationResult(
        request_id="r1",
        stamp_ns=0,
        prompts=("a", "b"),
        masks=masks,
        confidences=conf,
        latency_s=0.1,
    )
    with pytest.raises(ValueError, match=r"SegmentationResult\.masks: shape must be \(1, \*, \*\)"):
        SegmentationResult(
            request_id="r1",
            stamp_ns=0,
            prompts=("a",),
            masks=masks,
            confidences=conf[:1],
            latency_s=0.1,
        )
    with pytest.raises(ValueError, match=r"SegmentationResult\.confidences: dtype"):
        SegmentationResult(
            request_id="r1",
            stamp_ns=0,
            prompts=("a", "b"),
            masks=masks,
            confidences=conf.astype(np.float64),
            latency_s=0.1,
        )


def test_health_and_queries() -> None:
    h = Health(
        node="fusion", stamp_ns=1, status="degraded", counters={"n": 3}, gauges={"p50": math.nan}
    )
    assert h.status == "degraded"
    with pytest.raises(ValueError, match=r"Health\.status"):
        Health(node="fusion", stamp_ns=1, status="fine", counters={}, gauges={})  # type: ignore[arg-type]
    with pytest.raises(TypeError, match=r"Health\.counters\['n'\]"):
        Health(node="fusion", stamp_ns=1, status="ok", counters={"n": 1.5}, gauges={})  # type: ignore[dict-item]
    assert CellQuery(x=1, y=-2.5) == CellQuery(x=1.0, y=-2.5)
    with pytest.raises(ValueError, match=r"CellQuery\.x"):
        CellQuery(x=math.inf, y=0.0)
    CellExplanationMsg(fields={"alpha": 0.1, "material": "grass", "mu": None, "n": 3})
    with pytest.raises(TypeError, match=r"CellExplanationMsg\.fields\['bad'\]"):
        CellExplanationMsg(fields={"bad": [1, 2]})  # type: ignore[dict-item]
