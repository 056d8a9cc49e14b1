"""service.ros2.convert: ROS messages (real CDR through rosbags) <-> travmap messages."""

from __future__ import annotations

import math
from typing import Any

import cv2
import numpy as np
import numpy.typing as npt
import pytest

from schemas.messages import DepthImage, Image, PointCloud, Transform
from service.ros2.convert import (
    add_tf_message,
    camera_info_from_ros,
    camera_info_to_ros,
    cloud_from_ros,
    compressed_image_from_ros,
    image_from_ros,
    image_to_ros,
    pointcloud2_records,
    pointcloud2_to_ros,
    pointcloud2_xyz,
    stamp_ns,
    transforms_from_ros,
    transforms_to_ros,
)
from service.ros2.errors import ConversionError
from service.ros2.kernels import compact_returns, compact_returns_reference
from service.ros2.synthetic import OUSTER_DTYPE
from service.runtime.poses import PoseBuffer
from tests.ros2_bags import ros1_store, ros2_store

STAMP = 1_700_000_000_123_456_789
ROS2 = ros2_store()
ROS1 = ros1_store()


def cdr(msg: Any, msgtype: str, store: Any = ROS2) -> Any:
    """Serialise and deserialise, as a bag or the wire delivers it (memoryview like Bag)."""
    raw = store.serialize_cdr(msg, msgtype)
    return store.deserialize_cdr(memoryview(bytes(raw)), msgtype)


def ros1(msg: Any, msgtype: str) -> Any:
    return ROS1.deserialize_ros1(bytes(ROS1.serialize_ros1(msg, msgtype)), msgtype)


def cloud_msg(rec: npt.NDArray[np.void], store: Any = ROS2, **kw: Any) -> Any:
    msg = pointcloud2_to_ros(store, rec, stamp_ns=STAMP, frame="os_lidar", **kw)
    return cdr(msg, "sensor_msgs/msg/PointCloud2", store) if store is ROS2 else msg


def ouster(h: int = 16, w: int = 64, nan_fraction: float = 0.08, seed: int = 0) -> Any:
    rng = np.random.default_rng(seed)
    rec = np.zeros((h, w), dtype=OUSTER_DTYPE)
    rec["x"], rec["y"], rec["z"] = (rng.uniform(-10, 10, (h, w)).astype(np.float32) for _ in "xyz")
    rec["ring"] = np.arange(h)[:, None]
    rec["intensity"] = rng.uniform(0, 100, (h, w))
    miss = rng.random((h, w)) < nan_fraction
    for c in "xyz":
        rec[c][miss] = np.nan
    return rec, miss


# --- PointCloud2 --------------------------------------------------------------------


def test_ouster_layout_organised_with_nan_no_returns() -> None:
    rec, miss = ouster()
    msg = cloud_msg(rec, is_dense=False)
    assert (msg.point_step, msg.height, msg.width) == (48, 16, 64)
    out = cloud_from_ros(msg)
    assert out.total == 16 * 64
    assert out.no_return == int(miss.sum()) > 0
    assert out.cloud.frame == "os_lidar"
    assert out.cloud.stamp_ns == STAMP
    want = np.stack([rec["x"][~miss], rec["y"][~miss], rec["z"][~miss]], axis=1)
    np.testing.assert_array_equal(out.cloud.xyz, want)
    assert out.cloud.xyz.dtype == np.float32


def test_xyz_is_a_view_of_the_message_buffer() -> None:
    rec, _ = ouster()
    msg = cloud_msg(rec)
    xyz = pointcloud2_xyz(msg)
    assert xyz.shape == (16 * 64, 3)
    assert np.shares_memory(xyz, np.asarray(msg.data))
    assert np.shares_memory(pointcloud2_records(msg), np.asarray(msg.data))


def test_float64_at_odd_offsets_packed_points() -> None:
    dt = np.dtype(
        {"names": ["ring", "x", "y", "z", "i"], "formats": ["<u1", "<f8", "<f8", "<f8", "<u2"],
         "offsets": [0, 3, 11, 19, 27], "itemsize": 29}
    )  # fmt: skip
    rec = np.zeros(100, dtype=dt)
    rng = np.random.default_rng(1)
    for c in "xyz":
        rec[c] = rng.normal(0, 5, 100)
    out = cloud_from_ros(cloud_msg(rec))
    assert out.no_return == 0
    np.testing.assert_allclose(out.cloud.xyz[:, 0], rec["x"].astype(np.float32))
    np.testing.assert_allclose(out.cloud.xyz[:, 2], rec["z"].astype(np.float32))


def test_not_side_by_side_fields_are_gathered() -> None:
    dt = np.dtype(
        {"names": ["z", "x", "y"], "formats": ["<f4"] * 3, "offsets": [0, 8, 16], "itemsize": 24}
    )
    rec = np.zeros(10, dtype=dt)
    rec["x"], rec["y"], rec["z"] = np.arange(1, 11), np.arange(11, 21), np.arange(21, 31)
    xyz = pointcloud2_xyz(cloud_msg(rec))
    np.testing.assert_array_equal(xyz[:, 1], np.arange(11, 21))
    out = cloud_from_ros(cloud_msg(rec), fields=("nothing",))  # the numpy path
    np.testing.assert_array_equal(out.cloud.xyz[:, 2], np.arange(21, 31))


def test_zero_no_returns_are_dropped_and_counted() -> None:
    rec, _ = ouster(nan_fraction=0.0)
    zero = np.zeros(rec.shape, bool)
    zero[::3, ::5] = True
    for c in "xyz":
        rec[c][zero] = 0.0
    out = cloud_from_ros(cloud_msg(rec))
    assert out.no_return == int(zero.sum())
    assert not (out.cloud.xyz == 0).all(axis=1).any()
    # a point with one zero coordinate is a return
    rec2 = np.zeros(3, dtype=OUSTER_DTYPE)
    rec2["x"] = [0.0, 1.0, 0.0]
    assert cloud_from_ros(cloud_msg(rec2)).no_return == 2


def test_extra_fields_follow_the_kept_points() -> None:
    rec, miss = ouster()
    out = cloud_from_ros(cloud_msg(rec), fields=("intensity", "ring"))
    np.testing.assert_array_equal(out.cloud.fields["ring"], rec["ring"][~miss])
    assert out.cloud.fields["intensity"].dtype == np.float32


def test_padded_rows() -> None:
    rec, miss = ouster(h=4, w=8)
    msg = cloud_msg(rec)
    padded = np.zeros((4, msg.row_step + 16), np.uint8)
    padded[:, : msg.row_step] = np.asarray(msg.data).reshape(4, -1)
    msg.row_step += 16
    msg.data = padded.reshape(-1)
    out = cloud_from_ros(msg)
    assert out.no_return == int(miss.sum())
    np.testing.assert_array_equal(out.cloud.xyz[:, 1], rec["y"][~miss])


def test_big_endian_is_a_clear_error() -> None:
    rec, _ = ouster()
    msg = cloud_msg(rec)
    msg.is_bigendian = True
    with pytest.raises(ConversionError, match="big-endian"):
        cloud_from_ros(msg)


@pytest.mark.parametrize(
    ("change", "match"),
    [
        (lambda m: setattr(m, "data", np.asarray(m.data)[:-10]), "data has"),
        (lambda m: setattr(m, "fields", m.fields[:2]), "no field z"),
        (lambda m: setattr(m.fields[1], "datatype", 8), "must all be float32 or all float64"),
        (lambda m: setattr(m.fields[0], "datatype", 42), "unknown datatype"),
        (lambda m: setattr(m.fields[0], "offset", 46), "do not fit"),
        (lambda m: setattr(m, "row_step", 10), "row_step"),
        (lambda m: setattr(m.header, "frame_id", ""), "frame_id is empty"),
    ],
)
def test_malformed_clouds_name_the_problem(change: Any, match: str) -> None:
    rec, _ = ouster(h=2, w=4)
    msg = pointcloud2_to_ros(ROS2, rec, stamp_ns=STAMP, frame="os_lidar")
    change(msg)
    with pytest.raises(ConversionError, match=match):
        cloud_from_ros(msg)


@pytest.mark.parametrize("dtype", [np.float32, np.float64])
def test_compact_kernel_matches_the_reference(dtype: Any) -> None:
    rng = np.random.default_rng(3)
    a = rng.normal(0, 10, (3, 40, 50)).astype(dtype)
    a[:, rng.random((40, 50)) < 0.1] = np.nan
    a[0, rng.random((40, 50)) < 0.05] = np.inf
    a[:, rng.random((40, 50)) < 0.1] = 0.0
    x, y, z = a[0][:, ::1], a[1], a[2][:, :]
    fast, n_fast = compact_returns(x, y, z)
    ref, n_ref = compact_returns_reference(x, y, z)
    np.testing.assert_array_equal(fast, ref)
    assert n_fast == n_ref == fast.shape[0]
    assert 0 < fast.shape[0] < 2000
    # with the range gate: the same points as the reference, fewer than without
    gated, n_gated = compact_returns(x, y, z, min_range=2.0, max_range=12.0)
    ref_g, n_ref_g = compact_returns_reference(x, y, z, min_range=2.0, max_range=12.0)
    np.testing.assert_array_equal(gated, ref_g)
    assert n_gated == n_ref_g == n_fast
    assert 0 < gated.shape[0] < fast.shape[0]
    r = np.linalg.norm(gated.astype(np.float64), axis=1)
    assert ((r >= 2.0) & (r <= 12.0)).all()


def test_rosbags_ros1_cloud_converts_the_same() -> None:
    rec, miss = ouster(h=2, w=8)
    msg = ros1(
        pointcloud2_to_ros(ROS1, rec, stamp_ns=STAMP, frame="/os_lidar"),
        "sensor_msgs/msg/PointCloud2",
    )
    out = cloud_from_ros(msg)
    assert out.cloud.frame == "os_lidar"  # ROS 1's leading slash dropped
    assert out.no_return == int(miss.sum())


# --- Image / CompressedImage ---------------------------------------------------------


def image_msg(data: npt.NDArray[Any], encoding: str, *, pad: int = 0, store: Any = ROS2) -> Any:
    t = store.types
    raw = np.ascontiguousarray(data)
    h, w = raw.shape[:2]
    row = raw.reshape(h, -1).view(np.uint8)
    if pad:
        row = np.hstack([row, np.full((h, pad), 7, np.uint8)])
    msg = t["sensor_msgs/msg/Image"](
        header=t["std_msgs/msg/Header"](
            stamp=t["builtin_interfaces/msg/Time"](sec=STAMP // 10**9, nanosec=STAMP % 10**9),
            frame_id="camera_color_optical_frame",
        ),
        height=h, width=w, encoding=encoding, is_bigendian=0, step=row.shape[1],
        data=row.reshape(-1),
    )  # fmt: skip
    return cdr(msg, "sensor_msgs/msg/Image")


@pytest.mark.parametrize("enc", ["rgb8", "bgr8"])
def test_colour_images_are_views(enc: str) -> None:
    rgb = np.random.default_rng(0).integers(0, 255, (6, 5, 3), dtype=np.uint8)
    msg = image_msg(rgb, enc, pad=3)
    img = image_from_ros(msg)
    assert isinstance(img, Image)
    assert img.encoding == enc
    np.testing.assert_array_equal(img.data, rgb)
    assert np.shares_memory(img.data, np.asarray(msg.data))
    assert stamp_ns(msg) == STAMP == img.stamp_ns


def test_mono8_and_rgba8() -> None:
    mono = np.arange(20, dtype=np.uint8).reshape(4, 5)
    img = image_from_ros(image_msg(mono, "mono8"))
    assert isinstance(img, Image)
    assert img.encoding == "mono8"
    np.testing.assert_array_equal(img.data, mono)
    rgba = np.zeros((2, 3, 4), np.uint8)
    rgba[..., 0], rgba[..., 3] = 200, 255
    img = image_from_ros(image_msg(rgba, "rgba8"))
    assert isinstance(img, Image)
    assert (img.encoding, img.data.shape, int(img.data[0, 0, 0])) == ("rgb8", (2, 3, 3), 200)


def test_depth_16uc1_is_millimetres_and_32fc1_metres() -> None:
    mm = np.array([[0, 1000], [2500, 65535]], dtype=np.uint16)
    d = image_from_ros(image_msg(mm, "16UC1", pad=2))
    assert isinstance(d, DepthImage)
    m = d.metres()
    assert math.isnan(m[0, 0])
    np.testing.assert_allclose(m[0, 1:], [1.0])
    np.testing.assert_allclose(m[1], [2.5, 65.535], rtol=1e-6)
    metres = np.array([[1.25, np.nan]], dtype=np.float32)
    d = image_from_ros(image_msg(metres, "32FC1"))
    assert isinstance(d, DepthImage)
    assert d.scale is None
    np.testing.assert_array_equal(d.metres(), metres)


@pytest.mark.parametrize(
    ("change", "match"),
    [
        (lambda m: setattr(m, "encoding", "yuv422"), "not supported"),
        (lambda m: setattr(m, "data", np.asarray(m.data)[:-1]), "needs"),
        (lambda m: setattr(m, "step", 3), "step"),
        (lambda m: setattr(m, "height", 0), "empty"),
        (lambda m: setattr(m, "is_bigendian", 1), "big-endian"),
    ],
)
def test_bad_images_name_the_problem(change: Any, match: str) -> None:
    msg = image_msg(np.zeros((4, 4), np.uint16), "16UC1")
    change(msg)
    with pytest.raises(ConversionError, match=match):
        image_from_ros(msg)


def compressed(data: bytes, fmt: str) -> Any:
    t = ROS2.types
    msg = t["sensor_msgs/msg/CompressedImage"](
        header=t["std_msgs/msg/Header"](
            stamp=t["builtin_interfaces/msg/Time"](sec=1, nanosec=2), frame_id="cam"
        ),
        format=fmt,
        data=np.frombuffer(data, np.uint8),
    )
    return cdr(msg, "sensor_msgs/msg/CompressedImage")


def test_compressed_png_and_jpeg_decode_to_bgr() -> None:
    bgr = np.zeros((16, 24, 3), np.uint8)
    bgr[..., 2] = 200  # red in BGR
    ok, png = cv2.imencode(".png", bgr)
    assert ok
    img = compressed_image_from_ros(compressed(png.tobytes(), "png"))
    assert isinstance(img, Image)
    assert img.encoding == "bgr8"
    np.testing.assert_array_equal(img.data, bgr)
    ok, jpg = cv2.imencode(".jpg", bgr)
    img = compressed_image_from_ros(compressed(jpg.tobytes(), "rgb8; jpeg compressed bgr8"))
    assert isinstance(img, Image)
    assert abs(int(img.data[8, 12, 2]) - 200) < 8
    assert img.stamp_ns == 1_000_000_002


def test_compressed_depth_png() -> None:
    mm = np.array([[0, 1500], [3000, 4000]], dtype=np.uint16)
    ok, png = cv2.imencode(".png", mm)
    assert ok
    d = compressed_image_from_ros(
        compressed(bytes(12) + png.tobytes(), "16UC1; compressedDepth png")
    )
    assert isinstance(d, DepthImage)
    np.testing.assert_array_equal(d.data, mm)


def test_garbage_compressed_image_is_a_clear_error() -> None:
    with pytest.raises(ConversionError, match="not a readable JPEG/PNG"):
        compressed_image_from_ros(compressed(b"not an image at all", "jpeg"))


def test_image_round_trip_through_ros() -> None:
    rgb = np.random.default_rng(2).integers(0, 255, (3, 4, 3), dtype=np.uint8)
    src = Image(stamp_ns=STAMP, frame="cam", encoding="rgb8", data=rgb)
    back = image_from_ros(cdr(image_to_ros(ROS2, src), "sensor_msgs/msg/Image"))
    assert isinstance(back, Image)
    np.testing.assert_array_equal(back.data, rgb)
    depth = DepthImage(stamp_ns=STAMP, frame="cam", data=np.array([[7, 0]], np.uint16), scale=0.001)
    back_d = image_from_ros(cdr(image_to_ros(ROS2, depth), "sensor_msgs/msg/Image"))
    assert isinstance(back_d, DepthImage)
    np.testing.assert_array_equal(back_d.data, [[7, 0]])


# --- CameraInfo -------------------------------------------------------------------------


def test_camera_info_ros2_and_ros1() -> None:
    from schemas.messages import CameraInfo

    K = np.array([[600.0, 0, 320], [0, 610.0, 240], [0, 0, 1]])
    info = CameraInfo(
        stamp_ns=STAMP, frame="cam", width=640, height=480, K=K,
        distortion_model="plumb_bob", D=np.array([0.1, -0.05, 0.001, 0.0, 0.01]),
    )  # fmt: skip
    two = camera_info_from_ros(cdr(camera_info_to_ros(ROS2, info), "sensor_msgs/msg/CameraInfo"))
    one = camera_info_from_ros(ros1(camera_info_to_ros(ROS1, info), "sensor_msgs/msg/CameraInfo"))
    for got in (two, one):
        np.testing.assert_array_equal(got.K, K)
        assert (got.width, got.height, got.distortion_model) == (640, 480, "plumb_bob")
        np.testing.assert_allclose(got.D, info.D)
    zero = CameraInfo(stamp_ns=STAMP, frame="cam", width=640, height=480, K=K, D=np.zeros(0))
    assert camera_info_from_ros(camera_info_to_ros(ROS2, zero)).distortion_model == "none"


def test_camera_info_bad_k_and_model() -> None:
    from schemas.messages import CameraInfo

    K = np.array([[600.0, 0, 320], [0, 610.0, 240], [0, 0, 1]])
    info = CameraInfo(stamp_ns=STAMP, frame="cam", width=640, height=480, K=K, D=np.zeros(0))
    msg = camera_info_to_ros(ROS2, info)
    msg.k = np.zeros(9)
    with pytest.raises(ConversionError, match="fx, fy > 0"):
        camera_info_from_ros(msg)
    msg = camera_info_to_ros(ROS2, info)
    msg.distortion_model, msg.d = "equidistant", np.array([0.1, 0.2, 0.0, 0.0])
    with pytest.raises(ConversionError, match="equidistant"):
        camera_info_from_ros(msg)


# --- TF ----------------------------------------------------------------------------------


def pose(x: float, y: float, z: float, yaw_deg: float) -> npt.NDArray[np.float64]:
    c, s = math.cos(math.radians(yaw_deg)), math.sin(math.radians(yaw_deg))
    T = np.eye(4)
    T[:2, :2] = [[c, -s], [s, c]]
    T[:3, 3] = (x, y, z)
    return T


def test_tf_chain_map_odom_base_lidar() -> None:
    T_mo, T_ob, T_bl = pose(1, 2, 0, 30), pose(3, -1, 0, -45), pose(0.1, 0, 0.9, 90)
    buf = PoseBuffer()
    dyn = transforms_to_ros(ROS2, [
        Transform(stamp_ns=STAMP, parent="map", child="odom", matrix=T_mo),
        Transform(stamp_ns=STAMP, parent="odom", child="base_link", matrix=T_ob),
    ])  # fmt: skip
    static = transforms_to_ros(
        ROS2, [Transform(stamp_ns=0, parent="base_link", child="os_lidar", matrix=T_bl)]
    )
    add_tf_message(buf, cdr(static, "tf2_msgs/msg/TFMessage"), static=True)
    got = add_tf_message(buf, cdr(dyn, "tf2_msgs/msg/TFMessage"), static=False)
    assert [(t.parent, t.child) for t in got] == [("map", "odom"), ("odom", "base_link")]
    T = buf.lookup("map", "os_lidar", STAMP)
    assert T is not None
    np.testing.assert_allclose(T, T_mo @ T_ob @ T_bl, atol=1e-9)


def test_ros1_tf_frames_lose_the_leading_slash() -> None:
    msg = transforms_to_ros(
        ROS1,
        [Transform(stamp_ns=STAMP, parent="/odom", child="/base_link", matrix=pose(1, 0, 0, 0))],
    )
    (t,) = transforms_from_ros(ros1(msg, "tf2_msgs/msg/TFMessage"))
    assert (t.parent, t.child, t.stamp_ns) == ("odom", "base_link", STAMP)


def test_zero_quaternion_is_a_clear_error() -> None:
    msg = transforms_to_ros(
        ROS2, [Transform(stamp_ns=STAMP, parent="odom", child="base_link", matrix=np.eye(4))]
    )
    q = msg.transforms[0].transform.rotation
    q.x = q.y = q.z = q.w = 0.0
    with pytest.raises(ConversionError, match="odom -> base_link"):
        transforms_from_ros(msg)


def test_from_ros_dispatches_by_type_name() -> None:
    from service.ros2.convert import from_ros

    rec, miss = ouster(h=2, w=8)
    (cloud,) = from_ros(cloud_msg(rec), "sensor_msgs/msg/PointCloud2")
    assert isinstance(cloud, PointCloud)
    assert len(cloud) == int((~miss).sum())
    tf = transforms_to_ros(ROS2, [
        Transform(stamp_ns=STAMP, parent="map", child="odom", matrix=np.eye(4)),
        Transform(stamp_ns=STAMP, parent="odom", child="base_link", matrix=np.eye(4)),
    ])  # fmt: skip
    assert [t.child for t in from_ros(tf, "tf2_msgs/msg/TFMessage")] == ["odom", "base_link"]  # type: ignore[union-attr]
    with pytest.raises(ConversionError, match="no conversion for std_msgs/msg/String"):
        from_ros(ROS2.types["std_msgs/msg/String"](data="x"), "std_msgs/msg/String")


def test_data_as_bytes_or_a_list_is_read_too() -> None:
    rec, miss = ouster(h=2, w=4)
    msg = pointcloud2_to_ros(ROS2, rec, stamp_ns=STAMP, frame="os_lidar")
    raw = np.asarray(msg.data).tobytes()
    msg.data = raw
    assert cloud_from_ros(msg).no_return == int(miss.sum())
    img = image_msg(np.arange(6, dtype=np.uint8).reshape(2, 3), "mono8")
    img.data = list(np.asarray(img.data))
    out = image_from_ros(img)
    assert isinstance(out, Image)
    np.testing.assert_array_equal(out.data, [[0, 1, 2], [3, 4, 5]])
    img.data = ["x"]
    with pytest.raises(ConversionError, match="not a byte array"):
        image_from_ros(img)


def test_range_gate_matches_the_maps_own() -> None:
    """Points gated in the reader are exactly those sensor_to_world would drop."""
    from workers.geometry import sensor_to_world

    rec, miss = ouster(h=32, w=64)
    out = cloud_from_ros(cloud_msg(rec), range_m=(0.5, 12.0))
    full = cloud_from_ros(cloud_msg(rec))
    assert out.no_return == full.no_return == int(miss.sum())
    assert out.out_of_range == len(full.cloud) - len(out.cloud) > 0
    kept, _ = sensor_to_world(full.cloud.xyz, np.eye(4), min_range=0.5, max_range=12.0)
    np.testing.assert_array_equal(kept, out.cloud.xyz.astype(np.float64))
    with pytest.raises(ValueError, match="cannot be combined"):
        cloud_from_ros(cloud_msg(rec), range_m=(0.5, 12.0), fields=("ring",))
