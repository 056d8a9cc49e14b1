"""``travmap map BAG``: real bags (rosbags-written) in every storage, mapped end to end."""

from __future__ import annotations

import json
import shutil
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import pytest

from service.cli import main as cli
from service.ros2.synthetic import TOPIC_POINTS, RampScene
from tests.ros2_bags import ramp_and_flat, write_bag

SCENE = RampScene(ramp_deg=15.0)


def run_map(
    capsys: pytest.CaptureFixture[str], bag: Path, out: Path, *argv: str
) -> tuple[int, dict[str, Any], str, str]:
    rc = cli(["map", str(bag), "--out", str(out), "--json", *argv])
    stdout, stderr = capsys.readouterr()
    lines = stdout.strip().splitlines()
    stats = json.loads(lines[-1]) if lines and lines[-1].startswith("{") else {}
    return rc, stats, stdout, stderr


@pytest.mark.parametrize("storage", ["mcap", "mcap-dir", "sqlite3", "ros1"])
def test_ramp_slope_and_flat_ground_in_every_storage(
    storage: Any, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    bag = write_bag(tmp_path, storage, scene=SCENE)
    out = tmp_path / "out"
    rc, stats, stdout, _ = run_map(capsys, bag.path, out)
    assert rc == 0, stdout
    ramp, flat = ramp_and_flat(out, SCENE)
    assert ramp.size > 100
    assert flat.size > 500
    assert abs(float(np.median(ramp)) - 15.0) < 1.0
    assert float(np.percentile(np.abs(ramp - 15.0), 90)) < 1.0
    assert float(np.percentile(flat, 95)) < 1.5
    # the conventions of `travmap grid`
    slope = np.load(out / "slope_deg.npy")
    trav = np.load(out / "traversability.npy")
    mu = np.load(out / "friction_mu.npy")
    assert slope.dtype == np.float32
    assert trav.dtype == np.int8
    assert mu.dtype == np.float32
    assert slope.shape == trav.shape == mu.shape
    assert int(trav.min()) == -1
    assert int(trav[trav >= 0].min()) >= 0
    assert int(trav.max()) <= 100
    assert np.isnan(mu).all()  # geometry-only: no friction measured
    grid = json.loads((out / "grid.json").read_text())
    assert grid["frame"] == "map"
    assert (grid["height"], grid["width"]) == slope.shape
    for name in ("slope_deg", "friction_mu", "traversability"):
        png = cv2.imread(str(out / f"{name}.png"))
        assert png is not None
        assert png.shape[0] > slope.shape[0]  # title bar and legend around the grid
    # the stats
    assert stats["scans"] == bag.counts[TOPIC_POINTS] == 20
    assert stats["no_pose"] == 0
    assert stats["messages_read"] == bag.counts
    assert stats["topics"]["lidar"] == TOPIC_POINTS
    assert stats["topics"]["depth"] == "/camera/depth/image_rect_raw"
    assert stats["topics"]["color"] == "/camera/color/image_raw"
    assert stats["topics"]["info"] == "/camera/color/camera_info"
    assert stats["perception"] == "geometry-only"
    assert 0.5 < stats["points_no_return"] / stats["points"] < 0.7  # misses + 8 % NaN
    assert stats["frames_camera"] == bag.counts["/camera/color/image_raw"]
    assert stats["speed_x_real_time"] > 0
    assert abs(stats["bag_duration_s"] - 2.0) < 0.2
    assert "geometry-only" in stdout
    assert f"lidar {TOPIC_POINTS}" in stdout


def test_zero_no_returns_give_the_same_map(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    nan_bag = write_bag(tmp_path / "a", "mcap", scene=SCENE, camera=False)
    zero_bag = write_bag(tmp_path / "b", "mcap", scene=SCENE, camera=False, no_return="zero")
    rc1, s1, _, _ = run_map(capsys, nan_bag.path, tmp_path / "o1")
    rc2, s2, _, _ = run_map(capsys, zero_bag.path, tmp_path / "o2")
    assert rc1 == rc2 == 0
    assert s1["points_no_return"] == s2["points_no_return"] > 0
    np.testing.assert_array_equal(
        np.load(tmp_path / "o1" / "slope_deg.npy"), np.load(tmp_path / "o2" / "slope_deg.npy")
    )


def test_no_map_frame_falls_back_to_odom(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    bag = write_bag(tmp_path, "mcap", scene=SCENE, camera=False, map_frame=False)
    rc, stats, stdout, _ = run_map(capsys, bag.path, tmp_path / "out")
    assert rc == 0
    assert stats["world_frame"] == "odom"
    assert "no 'map' frame" in stdout
    assert json.loads((tmp_path / "out" / "grid.json").read_text())["frame"] == "odom"
    # an explicit frame that is not there is an error, not a silent fallback
    rc, _, _, stderr = run_map(capsys, bag.path, tmp_path / "o2", "--world-frame", "map")
    assert rc == 2
    assert "'map' is not in the bag's TF" in stderr


def test_topic_overrides_and_skipped_topics(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    bag = write_bag(tmp_path, "mcap", scene=SCENE, extra_topics=True)
    rc, stats, stdout, _ = run_map(
        capsys, bag.path, tmp_path / "out", "--lidar-topic", "/lidar/second",
        "--info-topic", "/camera/color/camera_info",
    )  # fmt: skip
    assert rc == 0, stdout
    assert stats["topics"]["lidar"] == "/lidar/second"
    assert (
        stats["skipped_topics"][TOPIC_POINTS]["reason"] == "another topic of this type was chosen"
    )
    assert stats["skipped_topics"]["/diagnostics_text"] == {
        "type": "std_msgs/msg/String", "messages": 3, "reason": "unknown type",
    }  # fmt: skip
    assert stats["scans"] == 20
    rc, _, _, stderr = run_map(capsys, bag.path, tmp_path / "o2", "--lidar-topic", "/nope")
    assert rc == 2
    assert "/nope is not in the bag" in stderr
    rc, _, _, stderr = run_map(capsys, bag.path, tmp_path / "o3", "--lidar-topic", "/tf")
    assert rc == 2
    assert "expected sensor_msgs/msg/PointCloud2" in stderr


def test_missing_and_unknown_files_are_usage_errors(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    rc, _, _, stderr = run_map(capsys, tmp_path / "nope.mcap", tmp_path / "out")
    assert rc == 2
    assert "no such file" in stderr
    (tmp_path / "x.txt").write_text("hi")
    rc, _, _, stderr = run_map(capsys, tmp_path / "x.txt", tmp_path / "out")
    assert rc == 2
    assert "unknown bag format '.txt'" in stderr
    (tmp_path / "folder").mkdir()
    rc, _, _, stderr = run_map(capsys, tmp_path / "folder", tmp_path / "out")
    assert rc == 2
    assert "without metadata.yaml" in stderr


@pytest.mark.parametrize("storage", ["sqlite3", "ros1"])
def test_truncated_bag_is_a_clear_error(
    storage: Any, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    bag = write_bag(tmp_path, storage, camera=False)
    f = bag.path if bag.path.is_file() else next(bag.path.glob("*.db3"))
    data = f.read_bytes()
    f.write_bytes(data[: len(data) // 2])
    rc, _, _, stderr = run_map(capsys, bag.path, tmp_path / "out")
    assert rc == 2
    assert str(bag.path) in stderr
    assert "cannot open" in stderr


def test_truncated_mcap_keeps_what_was_mapped(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    bag = write_bag(tmp_path, "mcap", scene=SCENE, camera=False)
    full = bag.path.read_bytes()
    bag.path.write_bytes(full[: int(len(full) * 0.6)])
    out = tmp_path / "out"
    rc, stats, stdout, stderr = run_map(capsys, bag.path, out)
    assert rc == 1
    assert str(bag.path) in stderr
    assert "truncated" in stderr
    assert "has no summary" in stdout
    assert 0 < stats["scans"] < 20
    assert "truncated" in stats["error"]
    ramp, _ = ramp_and_flat(out, SCENE)  # what was read is mapped and written
    assert np.isfinite(np.load(out / "slope_deg.npy")).sum() > 1000
    assert ramp.size == 0 or abs(float(np.median(ramp)) - 15.0) < 1.0


def test_map_help_explains(capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(SystemExit):
        cli(["map", "--help"])
    text = capsys.readouterr().out
    for word in ("--lidar-topic", "--world-frame", "--json", "--config"):
        assert word in text


def test_bag_folder_copy_still_reads(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    bag = write_bag(tmp_path, "sqlite3", camera=False)
    moved = shutil.copytree(bag.path, tmp_path / "moved")
    rc, stats, _, _ = run_map(capsys, moved, tmp_path / "out")
    assert rc == 0
    assert stats["format"] == "rosbag2 folder"
