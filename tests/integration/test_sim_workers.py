"""Simulated workers without the simulator: frames known by sight (issue 19 section 10).

* :class:`workers.sim.scene_frames.SceneFrames` recognises a JPEG of a
  rendered frame among all the frames of the path and gives its full-size
  labels, exactly as rendered; an image it never rendered is no match.
* ``travmap worker recognize --backend sim`` with no ``--vlm-url`` answers
  through the pool client from its own VLM simulator, over its own HTTP, on
  a frame of the scene named by ``--scene``.

The whole README layout (router, serve, both workers, replay of a recorded
bag) is tests/integration/test_deploy_split.py's (slow).
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest

from service.perception.client import PoolRecognizer
from service.runtime.bus import Bus, BusConfig
from service.runtime.keys import Keys
from service.sim_node import material_table
from tests.conftest import eventually, free_tcp_port
from tests.integration.test_service import SHORT_SCENE, SMALL_CAMERA
from workers.sim.scene import load_scene
from workers.sim.scene_frames import SceneFrames
from workers.sim.simulator import Simulator


def _jpeg(rgb: np.ndarray, quality: int = 90) -> np.ndarray:
    ok, enc = cv2.imencode(".jpg", np.ascontiguousarray(rgb[:, :, ::-1]),
                           [cv2.IMWRITE_JPEG_QUALITY, quality])  # fmt: skip
    assert ok
    out: np.ndarray = np.ascontiguousarray(cv2.imdecode(enc, cv2.IMREAD_COLOR)[:, :, ::-1])
    return out


def _spawn(args: list[str], log: Path) -> subprocess.Popen[bytes]:
    cmd = [sys.executable, "-m", "service", "worker", "recognize", *args]
    env = dict(os.environ, PYTHONUNBUFFERED="1")
    return subprocess.Popen(cmd, stdout=log.open("wb"), stderr=subprocess.STDOUT, env=env)


@pytest.fixture(scope="module")
def scene_file(tmp_path_factory: pytest.TempPathFactory) -> Path:
    path = tmp_path_factory.mktemp("scene") / "short.json"
    path.write_text(json.dumps(SHORT_SCENE))
    return path


def test_scene_frames_recognise_a_jpeg_frame_by_sight_and_render_its_labels(
    scene_file: Path,
) -> None:
    sim = Simulator(load_scene(str(scene_file)), camera=SMALL_CAMERA, lidar_rate_hz=None)
    frames = SceneFrames(sim, scale=2)
    assert len(frames) == sim.n_camera_frames == 181
    for seq in (3, 60, 120, 177):
        frame = sim.camera_frame(seq)
        got = frames.match(_jpeg(frame.rgb))
        assert got is not None
        stamp, labels = got
        # The frame itself (10 Hz: its neighbours are 0.1 s of driving away), not a neighbour.
        assert stamp == round(seq / 10.0 * 1e9)
        np.testing.assert_array_equal(labels, frame.labels)
        latest = frames.latest()
        assert latest is not None
        assert latest[0] == stamp
    # A playback that kept the bag's stamps (sim time, `sim record` starts at 0) by stamp:
    by_stamp = frames.labels_for(round(4.2 * 1e9))
    assert by_stamp is not None
    np.testing.assert_array_equal(by_stamp, sim.camera_frame(42).labels)
    assert frames.labels_for(round(4.25 * 1e9)) is None  # between two frames
    # An image it never rendered is no match.
    rng = np.random.default_rng(0)
    assert frames.match(rng.integers(0, 256, frame.rgb.shape, dtype=np.uint8)) is None
    with pytest.raises(TypeError, match="nothing can be registered"):
        frames.register(1, frame.rgb, frame.labels)


@pytest.mark.timeout(90)
async def test_worker_recognize_sim_without_a_url_runs_its_own_vlm_simulator(
    tmp_path: Path, scene_file: Path
) -> None:
    ep = f"tcp/127.0.0.1:{free_tcp_port()}"
    log = tmp_path / "worker.log"
    proc = _spawn(
        ["--backend", "sim", "--scene", str(scene_file), "--sim-latency", "0.05",
         "--name", "vlm0", "--zenoh-connect", ep], log,
    )  # fmt: skip
    sim = Simulator(load_scene(str(scene_file)))  # the default camera, as `sim record` renders
    table = material_table(sim.scene)
    try:
        async with Bus.open(BusConfig(listen=(ep,), shared_memory=False)) as bus:
            client = PoolRecognizer(bus, keys=Keys(), timeout_s=10.0)
            client.start()
            assert await eventually(lambda: client.workers_alive == 1, timeout_s=60.0), (
                log.read_text()
            )
            answer = await client.recognize(_jpeg(sim.camera_frame(100).rgb))
            await client.aclose()
    finally:
        proc.send_signal(signal.SIGINT)
        rc = proc.wait(10)
    assert rc == 0, log.read_text()
    names = [m.name for m in answer.materials]
    ids = [table.lookup(n) for n in names]
    # The short scene's ground is concrete (mu 0.75): the frame's largest material.
    assert ids[0] == table.names.index("concrete"), names
    assert answer.materials[0].mu == pytest.approx(0.75, abs=0.1 + 1e-9)
    assert "Traceback" not in log.read_text()
