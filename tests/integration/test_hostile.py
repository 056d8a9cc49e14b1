"""Well-formed messages with hostile content, sent into a running service.

Real Zenoh sessions on loopback: a robot session publishes a valid scene
(pose, one flat scan, one camera frame) until the map holds slope, friction
and traversability, then sends what a broken driver or an attacker would —
every message decodes, and every one carries a real frame's stamp so it gets
past the pose lookup to the kernels:

* clouds all NaN, with inf, empty, and 1e9 m away;
* a mono8 colour frame, 1x1 frames, depth at another size than colour,
  depth that matches no colour frame, intrinsics for another size;
* a transform that puts the robot 1e9 m away, and one 500 m from its last
  pose 0.5 s later, each followed by a good scan at its stamp. Before the
  pose plausibility check (service.runtime.poses) the service took them and slid its
  resident window there (the moments went from 128 x 128 to 128 x 1600
  cells); now both are refused (``poses_refused``) and the scans find no pose.

Each is counted and skipped; no cell of the map changes, and the service
keeps running (it still answers ``map/explain``).
"""

from __future__ import annotations

import asyncio
import time
from typing import Any

import numpy as np
import pytest
from conftest import free_tcp_port

from schemas.codec import encode
from schemas.messages import CameraInfo, CellQuery, DepthImage, Image, PointCloud, Transform
from service.pipelines import Orchestrator
from service.runtime.bus import Bus, BusConfig
from service.runtime.config import ServiceConfig
from service.runtime.keys import Keys
from workers.perception.fake import ScriptedRecognizer, ScriptedSegmenter
from workers.perception.protocols import MaterialGuess

H, W = 48, 64
T0 = 1_000_000_000_000  # a real frame's stamp, ns
K = np.array([[50.0, 0, 31.5], [0, 50.0, 23.5], [0, 0, 1]])


def _tf(parent: str, child: str, stamp: int, t: tuple[float, float, float], R: Any = None) -> bytes:
    m = np.eye(4)
    if R is not None:
        m[:3, :3] = R
    m[:3, 3] = t
    return encode(Transform(stamp_ns=stamp, parent=parent, child=child, matrix=m))


def _cloud(xyz: np.ndarray, stamp: int = T0) -> bytes:
    return encode(PointCloud(stamp_ns=stamp, frame="lidar", xyz=xyz.astype(np.float32), fields={}))


def _rgb(h: int = H, w: int = W, stamp: int = T0, encoding: str = "rgb8") -> bytes:
    shape = (h, w) if encoding == "mono8" else (h, w, 3)
    data = np.full(shape, 128, np.uint8)
    return encode(Image(stamp_ns=stamp, frame="camera", encoding=encoding, data=data))  # type: ignore[arg-type]


def _depth(h: int = H, w: int = W, stamp: int = T0) -> bytes:
    d = np.ones((h, w), np.float32)
    return encode(DepthImage(stamp_ns=stamp, frame="camera", data=d))


def _info(w: int = W, h: int = H) -> bytes:
    return encode(CameraInfo(stamp_ns=T0, frame="camera", width=w, height=h, K=K, D=np.zeros(0)))


def _flat_scan() -> np.ndarray:
    rng = np.random.default_rng(0)
    xy = rng.uniform(-3, 3, (4000, 2))
    return np.column_stack([xy, np.full(4000, -1.0)])  # ground 1 m below the sensor


def _snapshot(orch: Orchestrator) -> dict[str, np.ndarray]:
    return {k: np.array(v, copy=True) for k, v in orch.map.layers.items()}


async def _until(pred: Any, timeout_s: float = 10.0) -> bool:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if pred():
            return True
        await asyncio.sleep(0.02)
    return bool(pred())


@pytest.mark.timeout(60)
async def test_hostile_content_is_counted_and_changes_no_cell() -> None:
    port = free_tcp_port()
    ep = f"tcp/127.0.0.1:{port}"
    keys = Keys(robot="hostile")
    cfg = ServiceConfig().replace(
        vlm={"min_interval_s": 0.0}, service={"pose_wait_s": 0.2, "health_period_s": 0.2}
    )
    recognizer = ScriptedRecognizer(
        [[MaterialGuess(name="concrete", mu=0.7, confidence=0.9)]], repeat_last=True
    )
    segmenter = ScriptedSegmenter({"concrete": (np.ones((H, W), bool), 0.9)})
    async with (
        Bus.open(BusConfig(listen=(ep,), shared_memory=False)) as sbus,
        Bus.open(BusConfig(connect=(ep,), shared_memory=False)) as rbus,
    ):
        orch = Orchestrator(cfg, sbus, keys, recognizer, segmenter, node="hostile")
        stop = asyncio.Event()
        service = asyncio.create_task(orch.run(stop))
        pub = {
            name: rbus.publisher(key, congestion="block")
            for name, key in (
                ("tf", keys.tf), ("tf_static", keys.tf_static), ("lidar", keys.lidar),
                ("color", keys.camera_color), ("depth", keys.camera_depth),
                ("info", keys.camera_info),
            )
        }  # fmt: skip
        assert await pub["lidar"].wait_matching(5.0)
        down = np.diag([1.0, -1.0, -1.0])  # optical frame looking straight down
        stats = orch.stats

        # A valid scene, until slope, friction and traversability are in the map.
        async def good() -> None:
            pub["tf_static"].put(_tf("base_link", "lidar", 0, (0, 0, 1)))
            pub["tf_static"].put(_tf("base_link", "camera", 0, (0, 0, 1), down))
            pub["tf"].put(_tf("map", "base_link", T0, (0, 0, 0)))
            pub["info"].put(_info())
            pub["lidar"].put(_cloud(_flat_scan()))
            pub["color"].put(_rgb())
            pub["depth"].put(_depth())

        deadline = time.monotonic() + 20
        while stats["frames_segmented"] < 1 or stats["trav_updates"] < 1:
            assert time.monotonic() < deadline, dict(stats)
            await good()
            await asyncio.sleep(0.3)
        await asyncio.sleep(0.5)  # let fusion publish what is pending
        before = _snapshot(orch)
        assert np.isfinite(before["alpha"]).any()
        assert np.isfinite(before["fric_o"]).any()
        counts = dict(stats)

        nan = np.full((500, 3), np.nan)
        inf = _flat_scan()
        inf[::2] = np.inf
        hostile = [
            ("lidar", _cloud(nan)),
            ("lidar", _cloud(inf[::2])),  # every point inf
            ("lidar", _cloud(np.zeros((0, 3)))),
            ("lidar", _cloud(np.full((500, 3), 1e9))),
            ("color", _rgb(encoding="mono8")),
            ("depth", _depth()),
            ("color", _rgb(1, 1, stamp=T0 + 1)),
            ("depth", _depth(1, 1, stamp=T0 + 1)),
            ("color", _rgb(stamp=T0 + 2)),
            ("depth", _depth(H // 2, W // 2, stamp=T0 + 2)),
            ("depth", _depth(stamp=T0 + 3)),  # no colour frame with this stamp, ever
            # Poses no robot can have, each with a good scan at its stamp (more than the
            # pose tolerance from T0, less than a clock jump): with the pose taken, the
            # scan would land there and move the resident window.
            ("tf", _tf("map", "base_link", T0 + 500_000_000, (500.0, 0, 0))),
            ("lidar", _cloud(_flat_scan(), stamp=T0 + 500_000_000)),
            ("tf", _tf("map", "base_link", T0 + 800_000_000, (1e9, 0, 0))),
            ("lidar", _cloud(_flat_scan(), stamp=T0 + 800_000_000)),
        ]
        for name, payload in hostile:
            pub[name].put(payload)
            await asyncio.sleep(0.02)
        # Intrinsics for another size, then a frame of the old size.
        pub["info"].put(_info(W * 2, H * 2))
        await asyncio.sleep(0.05)
        pub["color"].put(_rgb(stamp=T0 + 4))
        pub["depth"].put(_depth(stamp=T0 + 4))

        def grew(key: str) -> int:
            return stats[key] - counts.get(key, 0)

        # 3 bad clouds (NaN, inf, empty: no finite point), 1 that adds no cell,
        # 4 bad camera pairs.
        watched = (
            "bad_messages",
            "scans_empty",
            "bad_frames",
            "seg_failures",
            "poses_refused",
            "no_pose",
        )
        assert await _until(
            lambda: grew("bad_messages") >= 3 and grew("scans_empty") >= 1
            and grew("bad_frames") >= 4 and grew("poses_refused") >= 2 and grew("no_pose") >= 2
        ), {k: grew(k) for k in watched}  # fmt: skip
        assert grew("poses_refused") == 2
        assert grew("pose_relocalised") == 0
        assert orch.rt.poses.lookup("map", "base_link", T0 + 500_000_000) is None
        assert grew("nonfinite_points") >= 500 + 2000
        await asyncio.sleep(0.5)
        after = _snapshot(orch)
        assert before.keys() == after.keys()
        for name, layer in before.items():
            assert layer.shape == after[name].shape, name
            assert np.array_equal(layer, after[name], equal_nan=layer.dtype.kind == "f"), name
        assert grew("scans") == 0
        assert grew("frames_segmented") == 0
        # Still serving.
        replies = await sbus.get(keys.map_explain, encode(CellQuery(x=0.1, y=0.1)), timeout_s=2.0)
        assert replies
        assert replies[0].ok
        assert not service.done()
        stop.set()
        await service
