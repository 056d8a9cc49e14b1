"""The arena's camera frames known by sight, for simulated perception without the simulator.

``travmap sim record`` writes the camera frames of a scene to a bag; played
back by ``travmap replay`` they reach the workers restamped to the wall
clock, with no simulator process to ask for their labels (``sim/labels``) or
to register them for the VLM simulator. :class:`SceneFrames` stands in: it
renders every camera frame of the scene's path once, small (the intrinsics
scaled by ``1 / scale``: 1/64 of the pixels, about 10 ms a frame), keeps a
thumbnail of each, and recognises an incoming image by its nearest
thumbnail, as :meth:`FrameRegistry.match` does for registered frames. The
label image of the frame recognised is rendered at full size on demand
(about 0.2 s for 848 x 480) and a few are kept.

A frame is found by what it looks like, never by its stamp, so any playback
of a recording of the same scene and camera works: restamped, looped, JPEG
(quality >= 50 moves a thumbnail by about one grey level; a frame's own
small rendering lies ~6 levels from it, its neighbours 0.1 s away further).
It is a :class:`FrameRegistry` (read-only: nothing is registered), so the
VLM simulator (:class:`workers.sim.vlm_server.VLMSimServer`) and
:func:`workers.sim.segmenter.registry_label_source` take it as they are.
"""

from __future__ import annotations

import dataclasses
import threading
from collections import OrderedDict
from collections.abc import Callable

import numpy as np
import numpy.typing as npt

from workers.perception.protocols import check_rgb
from workers.sim.frames import FrameRegistry
from workers.sim.simulator import Simulator

__all__ = ["SceneFrames"]


class SceneFrames(FrameRegistry):
    """Every camera frame of ``sim``'s path, recognised by sight.

    Args:
        sim: the simulator as recorded (scene, camera, seed: ``travmap sim
            record`` uses the default camera and ``--seed``).
        scale: thumbnails are taken from renderings ``scale`` times smaller
            per side (8: 106 x 60 for the default 848 x 480 camera).
        keep: full-size label images kept (the latest recognised).
        max_match_rms: as :class:`FrameRegistry` (8-bit grey levels).
        progress: called as ``progress(done, total)`` while indexing.

    Stamps: a frame's "stamp" here is its simulation time in ns (what
    ``travmap sim record`` writes with its start at 0), so
    :meth:`labels_for` also answers a playback that kept the bag's stamps.
    """

    def __init__(
        self,
        sim: Simulator,
        *,
        scale: int = 8,
        keep: int = 8,
        max_match_rms: float = 12.0,
        progress: Callable[[int, int], None] | None = None,
    ) -> None:
        super().__init__(maxlen=1, max_match_rms=max_match_rms)
        if scale < 1:
            msg = f"scale must be >= 1, got {scale}"
            raise ValueError(msg)
        if keep < 1:
            msg = f"keep must be >= 1, got {keep}"
            raise ValueError(msg)
        if sim.camera_rate_hz is None:
            msg = "the simulator has no camera (camera_rate_hz is None)"
            raise ValueError(msg)
        self.sim = sim
        self.camera_rate_hz = float(sim.camera_rate_hz)
        self.keep = keep
        cam = sim.camera
        small_cam = dataclasses.replace(
            cam,
            width=max(1, cam.width // scale),
            height=max(1, cam.height // scale),
            fx=cam.fx / scale,
            fy=cam.fy / scale,
            cx=None if cam.cx is None else cam.cx / scale,
            cy=None if cam.cy is None else cam.cy / scale,
        )
        small = Simulator(
            sim.scene, seed=sim.seed, camera=small_cam, lidar=sim.lidar,
            camera_rate_hz=sim.camera_rate_hz, lidar_rate_hz=None,
        )  # fmt: skip
        n = sim.n_camera_frames
        thumbs = np.empty((n, self.thumb_size[1], self.thumb_size[0], 3), np.float32)
        for seq in range(n):
            thumbs[seq] = self._thumb(small.camera_frame(seq).rgb)
            if progress is not None:
                progress(seq + 1, n)
        self._thumbs = thumbs
        self._render_lock = threading.Lock()  # one full-size rendering at a time
        self._labels: OrderedDict[int, npt.NDArray[np.int16]] = OrderedDict()
        self._latest: int | None = None

    def __len__(self) -> int:
        return len(self._thumbs)

    def stamps(self) -> tuple[int, ...]:
        return tuple(self._stamp(seq) for seq in range(len(self._thumbs)))

    def _stamp(self, seq: int) -> int:
        return round(seq / self.camera_rate_hz * 1e9)

    def register(
        self, stamp_ns: int, rgb: npt.NDArray[np.uint8], labels: npt.NDArray[np.integer]
    ) -> None:
        msg = "SceneFrames renders its frames itself; nothing can be registered"
        raise TypeError(msg)

    def _labels_of(self, seq: int) -> npt.NDArray[np.int16]:
        with self._render_lock:
            got = self._labels.get(seq)
            if got is None:
                got = self.sim.camera_frame(seq).labels.astype(np.int16)
                got.flags.writeable = False
                self._labels[seq] = got
                while len(self._labels) > self.keep:
                    self._labels.popitem(last=False)
            self._labels.move_to_end(seq)
            self._latest = seq
            return got

    def labels_for(self, stamp_ns: int) -> npt.NDArray[np.int16] | None:
        """The labels of the frame at simulation time ``stamp_ns`` exactly, or None."""
        seq = round(int(stamp_ns) * self.camera_rate_hz / 1e9)
        if not 0 <= seq < len(self._thumbs) or self._stamp(seq) != int(stamp_ns):
            return None
        return self._labels_of(seq)

    def match(self, rgb: npt.NDArray[np.uint8]) -> tuple[int, npt.NDArray[np.int16]] | None:
        """The frame of the path that looks most like ``rgb``: ``(sim time ns, labels)``."""
        thumb = self._thumb(check_rgb(rgb))
        rms = np.sqrt(np.mean((self._thumbs - thumb) ** 2, axis=(1, 2, 3)))
        seq = int(np.argmin(rms))
        if rms[seq] > self.max_match_rms:
            return None
        return self._stamp(seq), self._labels_of(seq)

    def latest(self) -> tuple[int, npt.NDArray[np.int16]] | None:
        """The frame recognised last, or None before the first."""
        seq = self._latest
        return None if seq is None else (self._stamp(seq), self._labels_of(seq))
