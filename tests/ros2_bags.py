"""Real bags for tests, written with rosbags (no ROS): the helper every ROS test reuses.

The bags come from :mod:`service.ros2.synthetic` (the same writer as
``travmap bench bag``): an organised Ouster-layout PointCloud2 over a ramp,
RGB + depth + CameraInfo, and the TF chain ``map -> odom -> base_link ->
os_lidar`` with ``/tf_static``. Small by default (64 x 512 points, 2 s) so a
test writes one in well under a second.

* ``write_bag(tmp_path, storage, **kw)``: one bag; storage ``mcap`` (a
  single ``.mcap``), ``mcap-dir`` (a rosbag2 folder), ``sqlite3`` (a rosbag2
  folder with a ``.db3``) or ``ros1`` (a ``.bag``).
* ``ros2_store()`` / ``ros1_store()``: the typestores the writers use (ROS 1
  with ``tf2_msgs/TFMessage`` registered), to build single messages.
* ``grid_xy(out_dir)``: the cell-centre coordinates of a ``travmap map``
  output, for checking slope by region.
* ``ramp_and_flat(out_dir, scene)``: the slope (deg) of the cells well
  inside the ramp, and of flat ground near the path.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any, Literal

import numpy as np
import numpy.typing as npt

from service.ros2.synthetic import RampScene, SyntheticBag, write_ramp_bag

__all__ = ["grid_xy", "ramp_and_flat", "ros1_store", "ros2_store", "write_bag"]

BagKind = Literal["mcap", "mcap-dir", "sqlite3", "ros1"]


def write_bag(tmp_path: Path, storage: BagKind = "mcap", **kw: Any) -> SyntheticBag:
    name = {"mcap": "bag.mcap", "mcap-dir": "bag_mcap", "sqlite3": "bag_db3", "ros1": "bag.bag"}
    kind = {"mcap": "mcap", "mcap-dir": "mcap", "sqlite3": "sqlite3", "ros1": "ros1"}[storage]
    return write_ramp_bag(tmp_path / name[storage], storage=kind, **kw)  # type: ignore[arg-type]


def ros2_store() -> Any:
    from rosbags.typesys import Stores, get_typestore

    return get_typestore(Stores.ROS2_JAZZY)


def ros1_store() -> Any:
    from rosbags.typesys import Stores, get_types_from_msg, get_typestore

    store = get_typestore(Stores.ROS1_NOETIC)
    store.register(
        get_types_from_msg("geometry_msgs/TransformStamped[] transforms", "tf2_msgs/msg/TFMessage")
    )
    return store


def grid_xy(out: Path) -> tuple[npt.NDArray[np.float64], npt.NDArray[np.float64]]:
    g = json.loads((out / "grid.json").read_text())
    res = g["resolution"]
    xs = g["origin_x"] + (np.arange(g["width"]) + 0.5) * res
    ys = g["origin_y"] + (np.arange(g["height"]) + 0.5) * res
    gx, gy = np.meshgrid(xs, ys)
    return gx, gy


def ramp_and_flat(
    out: Path, scene: RampScene
) -> tuple[npt.NDArray[np.float32], npt.NDArray[np.float32]]:
    """Known slopes (deg) inside the ramp, and on flat ground within 10 m, off the ramp."""
    slope = np.load(out / "slope_deg.npy")
    gx, gy = grid_xy(out)
    x0, x1, y0, y1 = scene.ramp_cells()
    known = np.isfinite(slope)
    ramp = known & (gx > x0) & (gx < x1) & (gy > y0) & (gy < y1)
    # flat: 1 m clear of the ramp's footprint (its edges are steps)
    off = (gx < scene.ramp_x0 - 1.0) | (np.abs(gy) > scene.ramp_half_width + 1.0)
    flat = known & off & (np.hypot(gx, gy) < 10.0)
    return slope[ramp], slope[flat]
