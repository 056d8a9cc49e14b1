"""``--record OUT.mcap``: the output grids, for ``ros2 bag play``, rosbags and Foxglove.

Two files, because no one MCAP file serves both audiences: rosbags (and
rosbag2's MCAP plugin) read only ``ros2msg`` schemas and refuse a file that
also holds Foxglove's protobuf ``foxglove.Grid`` (measured: rosbags 0.11
fails on the schema record), so:

* ``OUT.mcap``: a rosbag2 MCAP written with rosbags' ``Writer`` (profile
  ``ros2``, ``ros2msg`` schemas, CDR), with the topics the bridge publishes:
  ``/traversability`` (``nav_msgs/OccupancyGrid``, each full grid, offered as
  TRANSIENT_LOCAL so ``ros2 bag play`` latches it), ``/traversability_updates``
  (``map_msgs/OccupancyGridUpdate``, each window), ``/traversability/slope``
  and ``/traversability/friction`` (0..100 as :mod:`service.ros2.occupancy`
  scales them) with their ``_updates``;
* ``OUT.foxglove.mcap``: ``foxglove.Grid`` on ``/foxglove/traversability``
  (int8 0..100, -1 unknown), ``/foxglove/slope`` (float32 degrees) and
  ``/foxglove/friction`` (float32 mu), one per full grid, so Foxglove opens it
  with colour maps; and the same ROS 2 CDR channels, so one file shows both.

Messages are logged at the grid's stamp. :class:`GridRecorder` takes grids and
windows directly (``travmap map`` calls it); :meth:`GridRecorder.run` records
what a running service publishes on the bus (``serve``, ``demo``).
"""

from __future__ import annotations

import asyncio
import logging
import shutil
import time
from pathlib import Path
from typing import Any, Final

import numpy as np

from schemas.codec import decode
from schemas.errors import SchemaError
from schemas.messages import GridMap, GridWindow
from schemas.windows import GridAssembler
from service.ros2.errors import Ros2Error
from service.ros2.msgdefs import OCCUPANCY_GRID, OCCUPANCY_GRID_UPDATE, typestore
from service.ros2.occupancy import (
    friction_to_occupancy,
    occupancy_grid_cdr,
    occupancy_update_cdr,
    slope_to_occupancy,
)
from service.runtime.keys import Keys

__all__ = ["GridRecorder", "RecordError", "foxglove_path"]

log = logging.getLogger(__name__)

#: stream name -> (layer, to int8, ROS topic suffix)
_STREAMS: Final[dict[str, tuple[str, Any, str]]] = {
    "traversability": ("occupancy", lambda a: np.asarray(a, np.int8), ""),
    "slope": ("alpha", slope_to_occupancy, "/slope"),
    "friction": ("mu", friction_to_occupancy, "/friction"),
}


class RecordError(Ros2Error):
    """The recording cannot be written (path exists, disk full, ...)."""


def foxglove_path(path: Path) -> Path:
    """``OUT.mcap`` -> ``OUT.foxglove.mcap``."""
    return path.with_name(path.stem + ".foxglove.mcap")


def _stream_of(key: str, keys: Keys) -> str | None:
    return {
        keys.map_traversability: "traversability",
        keys.map_slope: "slope",
        keys.map_friction: "friction",
    }.get(key)


class GridRecorder:
    """Writes full grids and windows to the two files (see the module docstring).

    ``open()`` then ``write(stream, msg)`` with stream one of
    ``traversability``, ``slope``, ``friction``; ``close()`` finalises both
    files. ``topic`` is the ROS topic of the traversability grid.
    """

    def __init__(self, path: str | Path, *, topic: str = "/traversability") -> None:
        self.path = Path(path)
        if self.path.suffix != ".mcap":
            msg = f"--record: {self.path} must end in .mcap"
            raise RecordError(msg)
        self.topic = topic
        self.counts: dict[str, int] = {}
        self._writer: Any = None
        self._fox: Any = None
        self._fox_ctx: Any = None
        self._conns: dict[str, Any] = {}
        self._fox_grids: dict[str, Any] = {}
        self._fox_ros: dict[str, Any] = {}
        self._asm: dict[str, GridAssembler] = {}
        self._dir = self.path.with_name(f".{self.path.name}.partial")

    # -- files ------------------------------------------------------------------------
    def open(self) -> GridRecorder:
        from rosbags.rosbag2 import CompressionFormat, CompressionMode, StoragePlugin, Writer

        for p in (self.path, foxglove_path(self.path)):
            if p.exists():
                msg = f"--record: {p} exists already; not overwriting"
                raise RecordError(msg)
        if self._dir.exists():
            shutil.rmtree(self._dir)
        try:
            self._writer = Writer(self._dir, version=9, storage_plugin=StoragePlugin.MCAP)
            # zstd chunks (MCAP's own compression): grids compress ~10x, readers need nothing more.
            self._writer.set_compression(CompressionMode.STORAGE, CompressionFormat.ZSTD)
            self._writer.open()
            self._open_foxglove()
        except OSError as exc:
            msg = f"--record: cannot write {self.path}: {exc}"
            raise RecordError(msg) from None
        for name, (_, _, suffix) in _STREAMS.items():
            topic = self.topic + suffix
            self._add(name, topic, OCCUPANCY_GRID, latched=True)
            self._add(f"{name}_updates", f"{topic}_updates", OCCUPANCY_GRID_UPDATE, latched=False)
        return self

    def _open_foxglove(self) -> None:
        import foxglove
        from foxglove.channels import GridChannel
        from foxglove.mcap import MCAPWriteOptions

        self._fox_ctx = foxglove.Context()  # ours alone: nothing else logs into this file
        self._fox = foxglove.open_mcap(
            foxglove_path(self.path), context=self._fox_ctx, writer_options=MCAPWriteOptions()
        )
        for name in _STREAMS:
            self._fox_grids[name] = GridChannel(f"/foxglove/{name}", context=self._fox_ctx)

    def _add(self, name: str, topic: str, msgtype: str, *, latched: bool) -> None:
        import foxglove
        from rosbags.interfaces import (
            Qos,
            QosDurability,
            QosHistory,
            QosLiveliness,
            QosReliability,
            QosTime,
        )

        store = typestore()
        infinite = QosTime(sec=2147483647, nsec=4294967295)
        qos = Qos(
            history=QosHistory.KEEP_LAST,
            depth=1 if latched else 10,
            reliability=QosReliability.RELIABLE,
            durability=QosDurability.TRANSIENT_LOCAL if latched else QosDurability.VOLATILE,
            deadline=infinite,
            lifespan=infinite,
            liveliness=QosLiveliness.AUTOMATIC,
            liveliness_lease_duration=infinite,
            avoid_ros_namespace_conventions=False,
        )
        self._conns[name] = self._writer.add_connection(
            topic, msgtype, typestore=store, offered_qos_profiles=[qos]
        )
        text, _ = store.generate_msgdef(msgtype, ros_version=2)
        schema = foxglove.Schema(name=msgtype, encoding="ros2msg", data=text.encode())
        self._fox_ros[name] = foxglove.Channel(
            topic, schema=schema, message_encoding="cdr", context=self._fox_ctx
        )

    def close(self) -> None:
        """Finalise both files (idempotent); the rosbag2 MCAP becomes ``path``."""
        if self._writer is not None:
            self._writer.close()
            self._writer = None
            mcaps = sorted(self._dir.glob("*.mcap"))
            if mcaps:
                mcaps[0].rename(self.path)
            shutil.rmtree(self._dir, ignore_errors=True)
        if self._fox is not None:
            self._fox.close()
            self._fox = None

    def __enter__(self) -> GridRecorder:
        return self.open()

    def __exit__(self, *_exc: object) -> None:
        self.close()

    # -- messages ---------------------------------------------------------------------
    def write(self, stream: str, msg: GridMap | GridWindow) -> None:
        """Record one full grid (OccupancyGrid + foxglove.Grid) or window (an update)."""
        if stream not in _STREAMS:
            msg_ = f"unknown stream {stream!r} (one of {sorted(_STREAMS)})"
            raise ValueError(msg_)
        layer, to_int8, _ = _STREAMS[stream]
        if layer not in msg.layers:
            return
        stamp = msg.stamp_ns
        if isinstance(msg, GridMap):
            cdr = occupancy_grid_cdr(to_int8(msg.layers[layer]), msg.spec, stamp_ns=stamp)
            self._put(stream, cdr, stamp)
            self._fox_grid(stream, msg, layer)
        else:
            i0, _, j0, _ = msg.window
            cdr = occupancy_update_cdr(
                np.ascontiguousarray(to_int8(msg.layers[layer])),
                x=j0, y=i0, stamp_ns=stamp, frame=msg.spec.frame,
            )  # fmt: skip
            self._put(f"{stream}_updates", cdr, stamp)

    def _put(self, name: str, cdr: bytes, stamp: int) -> None:
        self._writer.write(self._conns[name], stamp, cdr)
        self._fox_ros[name].log(cdr, log_time=stamp)
        self.counts[name] = self.counts.get(name, 0) + 1

    def _fox_grid(self, stream: str, grid: GridMap, layer: str) -> None:
        from foxglove.messages import (
            Grid,
            PackedElementField,
            PackedElementFieldNumericType,
            Pose,
            Quaternion,
            Timestamp,
            Vector2,
            Vector3,
        )

        a = grid.layers[layer]
        if stream == "traversability":
            data, kind = np.ascontiguousarray(a, np.int8), PackedElementFieldNumericType.Int8
            field = "traversability"
        elif stream == "slope":
            data = np.degrees(np.asarray(a, np.float32)).astype(np.float32)
            kind, field = PackedElementFieldNumericType.Float32, "slope_deg"
        else:
            data = np.ascontiguousarray(a, np.float32)
            kind, field = PackedElementFieldNumericType.Float32, "mu"
        s = grid.spec
        sec, nsec = divmod(grid.stamp_ns, 1_000_000_000)
        # foxglove.Grid: rows along +y from the pose (the grid's corner), as our layers.
        msg = Grid(
            timestamp=Timestamp(sec=sec, nsec=nsec), frame_id=s.frame,
            pose=Pose(position=Vector3(x=s.origin_x, y=s.origin_y, z=0.0),
                      orientation=Quaternion(x=0.0, y=0.0, z=0.0, w=1.0)),
            column_count=s.width, cell_size=Vector2(x=s.resolution, y=s.resolution),
            row_stride=s.width * data.itemsize, cell_stride=data.itemsize,
            fields=[PackedElementField(name=field, offset=0, type=kind)], data=data.tobytes(),
        )  # fmt: skip
        self._fox_grids[stream].log(msg, log_time=grid.stamp_ns)
        self.counts[f"foxglove_{stream}"] = self.counts.get(f"foxglove_{stream}", 0) + 1

    # -- from the bus -----------------------------------------------------------------
    async def run(self, bus: Any, keys: Keys, stop: asyncio.Event) -> None:
        """Record the service's map streams until ``stop``; the files are closed at the end."""
        subs = [
            (name, bus.subscribe(Keys.stream(key), maxsize=256, history=1))
            for key in (keys.map_traversability, keys.map_slope, keys.map_friction)
            if (name := _stream_of(key, keys)) is not None
        ]

        async def one(name: str, sub: Any) -> None:
            asm = self._asm.setdefault(name, GridAssembler())
            async for sample in sub:
                try:
                    msg = decode(sample.payload)
                except SchemaError as exc:
                    log.warning("record: skipping a bad message on %s: %s", sample.key, exc)
                    continue
                # Only what applies (no stale or orphan windows): the file replays cleanly.
                if isinstance(msg, GridMap | GridWindow) and asm.push(msg):
                    self.write(name, msg)

        tasks = [asyncio.create_task(one(n, s)) for n, s in subs]
        t0 = time.monotonic()
        try:
            await stop.wait()
        finally:
            for t in tasks:
                t.cancel()
            await asyncio.gather(*tasks, return_exceptions=True)
            for _, s in subs:
                s.close()
            self.close()
            log.info("recorded %s in %.1f s to %s", self.counts, time.monotonic() - t0, self.path)
