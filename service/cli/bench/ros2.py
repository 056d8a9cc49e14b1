"""``travmap bench ros2``: the ROS 2 output's cost: CDR encoding and bytes per update.

* **Encoding** a ``nav_msgs/OccupancyGrid`` of ``--size`` x ``--size`` cells
  (target <= 1 ms at 400 x 400): ours (:func:`occupancy_grid_cdr`, struct
  headers + one copy of the int8 cells) against two peers that produce the
  same bytes — rosbags' generic ``serialize_cdr`` (building the message
  object included, as a caller must), and a pure-Python encode (the cells
  through ``struct.pack`` from a list, as a naive implementation does).
* **Bytes** of one update for square changed windows of ``--windows`` cells
  a side, on the same map: ``map_msgs/OccupancyGridUpdate`` against the full
  OccupancyGrid, and our own ``map/*`` windows (``GridWindow``) against the
  full ``GridMap`` for the traversability stream (int8 occupancy + bool mask)
  and the slope stream (three float32 layers). The ratio should follow the
  window's share of the map.
"""

from __future__ import annotations

import argparse
import struct
from typing import Any

import numpy as np

from service.cli.bench.common import median_ms, table

__all__ = ["add_arguments", "format_table", "run"]


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--size", type=int, default=400, help="grid cells per side (default 400)")
    parser.add_argument(
        "--windows",
        default="10,40,100",
        help="changed window sides, cells, comma-separated (default 10,40,100)",
    )
    parser.add_argument("--repeat", type=int, default=200, help="timed runs of ours (default 200)")
    parser.add_argument(
        "--peer-repeat", type=int, default=20, help="timed runs of each peer (default 20)"
    )


def _pure_python(values: Any, spec: Any, stamp_ns: int) -> bytes:
    """The naive peer: the same CDR, the cells packed one Python int at a time."""
    sec, nsec = divmod(stamp_ns, 1_000_000_000)
    fid = spec.frame.encode() + b"\x00"
    out = b"\x00\x01\x00\x00" + struct.pack("<iiI", sec, nsec, len(fid)) + fid
    out += b"\x00" * (-(len(out) - 4) % 4)
    out += struct.pack("<iIfII", sec, nsec, spec.resolution, spec.width, spec.height)
    out += b"\x00" * (-(len(out) - 4) % 8)
    out += struct.pack("<7d", spec.origin_x, spec.origin_y, 0.0, 0.0, 0.0, 0.0, 1.0)
    cells: list[int] = values.reshape(-1).tolist()
    packed: bytes = out + struct.pack(f"<I{len(cells)}b", len(cells), *cells)
    return packed


def run(args: argparse.Namespace) -> dict[str, Any]:
    from schemas.codec import encode
    from schemas.grid import GridSpec
    from schemas.messages import GridMap
    from schemas.windows import crop_window
    from service.ros2.msgdefs import OCCUPANCY_GRID, typestore
    from service.ros2.occupancy import occupancy_grid_cdr, occupancy_update_cdr

    n = args.size
    try:
        sides = [int(s) for s in str(args.windows).split(",") if s]
    except ValueError:
        msg = f"--windows must be comma-separated ints, got {args.windows!r}"
        raise ValueError(msg) from None
    if n < 1 or not sides or any(not 1 <= s <= n for s in sides):
        msg = f"--size must be >= 1 and every window side in [1, {n}]"
        raise ValueError(msg)
    rng = np.random.default_rng(0)
    spec = GridSpec(origin_x=-50.0, origin_y=-50.0, resolution=0.25, width=n, height=n)
    occ = rng.integers(-1, 101, (n, n)).astype(np.int8)
    stamp = 1_700_000_000_123_456_789
    store = typestore()
    t = store.types

    def rosbags_encode() -> bytes:
        sec, nsec = divmod(stamp, 1_000_000_000)
        time_ = t["builtin_interfaces/msg/Time"](sec=sec, nanosec=nsec)
        origin = t["geometry_msgs/msg/Pose"](
            position=t["geometry_msgs/msg/Point"](x=spec.origin_x, y=spec.origin_y, z=0.0),
            orientation=t["geometry_msgs/msg/Quaternion"](x=0.0, y=0.0, z=0.0, w=1.0),
        )
        msg = t[OCCUPANCY_GRID](
            header=t["std_msgs/msg/Header"](stamp=time_, frame_id=spec.frame),
            info=t["nav_msgs/msg/MapMetaData"](
                map_load_time=time_, resolution=spec.resolution, width=n, height=n, origin=origin
            ),
            data=occ.reshape(-1),
        )
        return bytes(store.serialize_cdr(msg, OCCUPANCY_GRID))

    ours = occupancy_grid_cdr(occ, spec, stamp_ns=stamp)
    same = ours == rosbags_encode() == _pure_python(occ, spec, stamp)
    ours_ms = median_ms(lambda: occupancy_grid_cdr(occ, spec, stamp_ns=stamp), repeat=args.repeat)
    rosbags_ms = median_ms(rosbags_encode, repeat=args.peer_repeat, warmup=2)
    python_ms = median_ms(lambda: _pure_python(occ, spec, stamp), repeat=args.peer_repeat)

    full_ros = len(ours)
    # The messages the service sends: its own layer definitions over map-like layers.
    from service.pipelines.publish import slope_layers, traversability_layers

    L: dict[str, Any] = {
        "trav": rng.uniform(0, 100, (n, n)).astype(np.float32),
        "interp": rng.random((n, n)) > 0.5,
        "assumed": rng.random((n, n)) > 0.8,
        **{k: rng.random((n, n), dtype=np.float32) for k in ("alpha", "step", "rough")},
    }
    make_trav, trav_kinds = traversability_layers(L)
    make_slope, slope_kinds = slope_layers(L)
    assert callable(make_trav)
    assert callable(make_slope)
    trav = GridMap(stamp_ns=stamp, spec=spec, seq=1, layers=dict(make_trav(None)),
                   kinds=trav_kinds)  # fmt: skip
    slope = GridMap(stamp_ns=stamp, spec=spec, seq=1, layers=dict(make_slope(None)),
                    kinds=slope_kinds)  # fmt: skip
    full_trav, full_slope = len(encode(trav)), len(encode(slope))
    windows = []
    for s in sides:
        c0 = (n - s) // 2
        w = (c0, c0 + s, c0, c0 + s)
        upd = occupancy_update_cdr(
            np.ascontiguousarray(occ[c0 : c0 + s, c0 : c0 + s]),
            x=c0, y=c0, stamp_ns=stamp, frame=spec.frame,
        )  # fmt: skip
        windows.append(
            {
                "side": s,
                "cells_pct": round(100.0 * s * s / (n * n), 3),
                "ros_update_bytes": len(upd),
                "ros_update_pct_of_full": round(100.0 * len(upd) / full_ros, 3),
                "trav_window_bytes": len(encode(crop_window(trav, w))),
                "trav_window_pct_of_full": round(
                    100.0 * len(encode(crop_window(trav, w))) / full_trav, 3
                ),
                "slope_window_bytes": len(encode(crop_window(slope, w))),
                "slope_window_pct_of_full": round(
                    100.0 * len(encode(crop_window(slope, w))) / full_slope, 3
                ),
            }
        )
    return {
        "cells": n * n,
        "encode_ours_ms_median": round(ours_ms, 4),
        "encode_rosbags_ms_median": round(rosbags_ms, 4),
        "encode_pure_python_ms_median": round(python_ms, 3),
        "speedup_vs_rosbags": round(rosbags_ms / ours_ms, 1),
        "speedup_vs_pure_python": round(python_ms / ours_ms, 1),
        "same_bytes_as_peers": same,
        "target_ms": 1.0,
        "ros_full_bytes": full_ros,
        "trav_full_bytes": full_trav,
        "trav_layers": sorted(trav.layers),
        "slope_full_bytes": full_slope,
        "windows": windows,
    }


def format_table(r: dict[str, Any]) -> str:
    side = int(r["cells"] ** 0.5)
    enc = table(
        [
            ("ours (struct + one copy)", f"{r['encode_ours_ms_median']:.4f}", "1.0"),
            (
                "rosbags serialize_cdr",
                f"{r['encode_rosbags_ms_median']:.4f}",
                f"{r['speedup_vs_rosbags']}x slower",
            ),
            (
                "pure Python",
                f"{r['encode_pure_python_ms_median']:.3f}",
                f"{r['speedup_vs_pure_python']}x slower",
            ),
        ],
        header=(f"OccupancyGrid {side}x{side} encode", "ms (median)", "vs ours"),
    )
    rows = [
        (
            f"{w['side']}x{w['side']} ({w['cells_pct']}% of cells)",
            f"{w['ros_update_bytes']} ({w['ros_update_pct_of_full']}%)",
            f"{w['trav_window_bytes']} ({w['trav_window_pct_of_full']}%)",
            f"{w['slope_window_bytes']} ({w['slope_window_pct_of_full']}%)",
        )
        for w in r["windows"]
    ]
    rows.append(
        ("full grid", str(r["ros_full_bytes"]), str(r["trav_full_bytes"]),
         str(r["slope_full_bytes"]))
    )  # fmt: skip
    sizes = table(
        rows,
        header=("window", "OccupancyGridUpdate B", "map/traversability B", "map/slope B"),
    )
    same = "yes" if r["same_bytes_as_peers"] else "NO"
    return f"{enc}\nsame bytes as both peers: {same} (target <= {r['target_ms']} ms)\n\n{sizes}"
