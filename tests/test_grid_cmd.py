"""``travmap grid``: batch slope/step/roughness layers from one cloud file."""

from __future__ import annotations

import json
import math
import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
import numpy.typing as npt
import pytest

from service.cli import main as cli
from service.cli.grid import pose_matrix

DENSITY = 640.0  # points per m^2: ~40 per 0.25 m cell


def plane(
    rng: np.random.Generator, size: tuple[float, float], slope_x_deg: float = 0.0
) -> npt.NDArray[np.float64]:
    """A plane over (0, sx) x (0, sy) rising along +x, 1 cm noise in z.

    xy stay 2 cm inside the rectangle, so the grid that covers it is known exactly."""
    n = round(size[0] * size[1] * DENSITY)
    xy = rng.uniform((0.02, 0.02), (size[0] - 0.02, size[1] - 0.02), (n, 2))
    z = math.tan(math.radians(slope_x_deg)) * xy[:, 0] + rng.normal(0.0, 0.01, n)
    return np.column_stack([xy, z])


def save(tmp_path: Path, pts: npt.NDArray[np.float64], name: str = "cloud.npy") -> Path:
    p = tmp_path / name
    np.save(p, pts.astype(np.float32))
    return p


def run(capsys: pytest.CaptureFixture[str], *argv: str) -> tuple[int, str, str]:
    rc = cli(["grid", *argv])
    out, err = capsys.readouterr()
    return rc, out, err


def test_writes_layers_grid_json_and_previews(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    rng = np.random.default_rng(0)
    pts = plane(rng, (4.0, 2.0), 16.15) + np.array([10.0, -5.0, 0.0])
    out_dir = tmp_path / "out"
    rc, out, err = run(
        capsys, str(save(tmp_path, pts)), "--resolution", "0.25", "--out", str(out_dir)
    )
    assert rc == 0, err
    grid = json.loads((out_dir / "grid.json").read_text())
    assert set(grid) == {"origin_x", "origin_y", "resolution", "width", "height", "frame"}
    assert (grid["origin_x"], grid["origin_y"], grid["resolution"]) == (10.0, -5.0, 0.25)
    assert (grid["width"], grid["height"], grid["frame"]) == (16, 8, "map")  # 4 m x 2 m
    layers = {n: np.load(out_dir / f"{n}.npy") for n in ("slope_deg", "step_m", "roughness_m")}
    for name, arr in layers.items():
        assert arr.shape == (grid["height"], grid["width"]), name
        assert arr.dtype == np.float32
    slope = layers["slope_deg"]
    assert np.nanmedian(slope) == pytest.approx(16.15, abs=0.5)
    assert np.nanmedian(layers["roughness_m"]) == pytest.approx(0.01, abs=0.004)
    # Row i, column j is the cell centred at origin + (j + 0.5, i + 0.5) * res: every
    # known cell lies over the cloud (x in [10, 14], y in [-5, -3]).
    i, j = np.nonzero(np.isfinite(slope))
    x = grid["origin_x"] + (j + 0.5) * grid["resolution"]
    y = grid["origin_y"] + (i + 0.5) * grid["resolution"]
    assert x.min() > 10.0
    assert x.max() < 14.0
    assert y.min() > -5.0
    assert y.max() < -3.0
    assert np.isfinite(slope).all()  # dense enough: every cell, edges too
    for name in layers:
        img = cv2.imread(str(out_dir / f"{name}.png"))
        assert img is not None, name
        assert img.shape[0] > 8, name
        assert img.shape[1] >= 16, name
    assert "slope median 16." in out
    assert f"{len(pts)} points" in out


@pytest.mark.parametrize(
    ("pose", "expect_deg"),
    [("0,0,0,0,10,0", 10.0), ("0,0,0,-7,0,0", 7.0), ("5,5,1,0,0,90", 0.0)],
)
def test_pose_is_metres_and_degrees_zyx(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], pose: str, expect_deg: float
) -> None:
    pts = plane(np.random.default_rng(1), (4.0, 2.0))
    out_dir = tmp_path / "out"
    rc, _, err = run(
        capsys, str(save(tmp_path, pts)), "--resolution", "0.25", "--out", str(out_dir),
        "--pose", pose,
    )  # fmt: skip
    assert rc == 0, err
    grid = json.loads((out_dir / "grid.json").read_text())
    slope = np.load(out_dir / "slope_deg.npy")
    assert np.nanmedian(slope) == pytest.approx(expect_deg, abs=0.3)
    if pose.endswith(",90"):  # yaw 90: the 4 m x 2 m cloud now spans 2 m in x, 4 m in y
        assert (grid["width"], grid["height"]) == (8, 16)
        assert grid["origin_x"] == pytest.approx(3.0)
        assert grid["origin_y"] == pytest.approx(5.0)


def test_pose_matrix_convention() -> None:
    T = pose_matrix("1,2,3,0,0,90")
    np.testing.assert_allclose(T[:3, :3] @ [1, 0, 0], [0, 1, 0], atol=1e-12)  # yaw about z
    np.testing.assert_allclose(T[:3, 3], [1, 2, 3])
    # ZYX: R = Rz(yaw) Ry(pitch) Rx(roll); roll first turns y toward z.
    R = pose_matrix("0,0,0,90,0,90")[:3, :3]
    np.testing.assert_allclose(R @ [0, 1, 0], [0, 0, 1], atol=1e-12)
    np.testing.assert_allclose(R @ [1, 0, 0], [0, 1, 0], atol=1e-12)


def test_max_range_and_min_points(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    pts = plane(np.random.default_rng(2), (8.0, 8.0)) - [4.0, 4.0, 0.0]
    beyond = int((np.linalg.norm(pts, axis=1) > 3.0).sum())
    out_dir = tmp_path / "out"
    args = [str(save(tmp_path, pts)), "--resolution", "0.5", "--out", str(out_dir)]
    rc, out, err = run(capsys, *args, "--max-range", "3")
    assert rc == 0, err
    assert f"{beyond} beyond --max-range" in out
    grid = json.loads((out_dir / "grid.json").read_text())
    assert grid["width"] <= 13  # a 6 m disc at 0.5 m
    assert grid["height"] <= 13
    known_default = np.isfinite(np.load(out_dir / "slope_deg.npy")).sum()
    rc, _, err = run(capsys, *args, "--max-range", "3", "--min-points", "400")
    assert rc == 0, err
    assert np.isfinite(np.load(out_dir / "slope_deg.npy")).sum() < known_default


def test_unreadable_or_malformed_files_exit_2_with_a_message(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    bad = tmp_path / "broken.pcd"
    bad.write_bytes(b"VERSION 0.7\nFIELDS a b c\n")
    rc, out, err = run(capsys, str(bad), "--resolution", "0.25", "--out", str(tmp_path / "o"))
    assert rc == 2
    assert "broken.pcd" in err
    assert "PCD" in err
    assert out == ""
    assert not (tmp_path / "o").exists()
    rc, _, err = run(
        capsys, str(tmp_path / "nope.ply"), "--resolution", "1", "--out", str(tmp_path)
    )
    assert rc == 2
    assert "cannot read" in err
    assert "nope.ply" in err
    rc, _, err = run(capsys, str(tmp_path / "x.xyz"), "--resolution", "1", "--out", str(tmp_path))
    assert rc == 2
    assert "unsupported point cloud extension" in err


@pytest.mark.parametrize(
    ("extra", "match"),
    [
        (["--pose", "1,2,3"], "6 comma-separated"),
        (["--pose", "0,0,0,0,nan,0"], "finite"),
        (["--resolution", "-0.5"], "must be a finite number > 0"),
    ],
)
def test_bad_options_exit_2(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], extra: list[str], match: str
) -> None:
    cloud = save(tmp_path, plane(np.random.default_rng(3), (1.0, 1.0)))
    with pytest.raises(SystemExit) as exc:
        cli(["grid", str(cloud), "--resolution", "0.25", "--out", str(tmp_path / "o"), *extra])
    assert exc.value.code == 2
    assert match in capsys.readouterr().err


def test_min_points_below_three_is_refused(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    cloud = save(tmp_path, plane(np.random.default_rng(4), (1.0, 1.0)))
    rc, _, err = run(
        capsys, str(cloud), "--resolution", "0.25", "--out", str(tmp_path), "--min-points", "2"
    )
    assert rc == 2
    assert "min_points" in err


def test_travmap_grid_as_a_process(tmp_path: Path) -> None:
    cloud = tmp_path / "c.npz"
    np.savez(cloud, xyz=plane(np.random.default_rng(5), (2.0, 2.0), 8.86).astype(np.float32))
    script = Path(sys.executable).with_name("travmap")
    cmd = [str(script)] if script.exists() else [sys.executable, "-m", "service"]
    out_dir = tmp_path / "o"
    proc = subprocess.run(
        [*cmd, "grid", str(cloud), "--resolution", "0.25", "--out", str(out_dir)],
        capture_output=True,
        text=True,
        timeout=60,
        check=False,
    )
    assert proc.returncode == 0, proc.stderr
    assert np.nanmedian(np.load(out_dir / "slope_deg.npy")) == pytest.approx(8.86, abs=0.5)
    bad = subprocess.run(
        [
            *cmd,
            "grid",
            str(tmp_path / "missing.npz"),
            "--resolution",
            "0.25",
            "--out",
            str(out_dir),
        ],
        capture_output=True,
        text=True,
        timeout=60,
        check=False,
    )
    assert bad.returncode == 2
    assert "missing.npz" in bad.stderr
