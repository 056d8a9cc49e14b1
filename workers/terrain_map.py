"""The global terrain map: every layer of one robot's map, updated by the kernels.

A small stateful class over a :class:`workers.grid.TiledGrid` that applies
the pure kernels in order — geometry (eqs. 1-3), friction projection and
fusion (eqs. 4-10), traversability (eqs. 11-15), interpolation (eqs. 16-18)
— and keeps track of the changed window, as a Nav2 layer does
(``updateBounds`` then ``updateCosts``). No I/O, no clock: callers pass
stamps in seconds (the one clock read is the CPU time per stage, ``cpu``, a
profile that changes nothing).
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field, replace
from typing import Any

import numpy as np
import numpy.typing as npt

from schemas.grid import GridSpec
from workers.friction import (
    CameraIntrinsics,
    FrictionObservation,
    FrictionParams,
    friction_mu,
    friction_occupancy,
    fuse_friction,
    project_masks,
)
from workers.geometry import (
    SlopeParams,
    accumulate_moments,
    fit_slope,
    fold_heights,
    sensor_to_world,
)
from workers.grid import LayerWindow, TiledGrid, TileStats, Window
from workers.interpolation import interpolate
from workers.map_kernels import finish_refit, finish_refits, rows_without, step_lethal_fast
from workers.tile_store import TileStore
from workers.traversability import (
    CellExplanation,
    TravParams,
    compute_traversability,
    explain_cell,
)
from workers.vertical import VerticalFilter, VerticalParams

__all__ = ["MapParams", "TerrainMap"]


@dataclass(frozen=True, kw_only=True)
class MapParams:
    resolution: float = 0.25
    tile_cells: int = 64
    # The resident window's side (m) and, optionally, its memory (MB of
    # layers): past either, the window slides and far tiles go to the store.
    max_extent_m: float = 400.0
    max_resident_mb: float | None = None
    frame: str = "map"
    slope: SlopeParams = field(default_factory=SlopeParams)
    # None: every point enters the plane fits, as in the paper.
    vertical: VerticalParams | None = field(default_factory=VerticalParams)
    friction: FrictionParams = field(default_factory=FrictionParams)
    trav: TravParams = field(default_factory=TravParams)
    # Beyond the paper: drop pixels that do not lie on the LiDAR's surface.
    surface_check: bool = True
    interpolation: bool = True
    interp_radius: int = 2
    # Beyond the paper: False leaves an unknown cell unknown (never interpolated)
    # where a measured cell of its 3 x 3 is lethal (docs/DESIGN.md "No guess beside
    # a lethal cell"). True fills it from its neighbours' mean, as eqs. 16-18 do.
    interp_beside_lethal: bool = True


LAYERS: tuple[tuple[str, str, Any, tuple[int, ...]], ...] = (
    ("moments", "f8", 0.0, (10,)),
    ("zmin", "f4", np.inf, ()),
    ("zmax", "f4", -np.inf, ()),
    ("zmean", "f4", np.nan, ()),
    ("vblock", "i4", -1, ()),
    ("alpha", "f4", np.nan, ()),
    ("step", "f4", np.nan, ()),
    ("rough", "f4", np.nan, ()),
    ("slope_t", "f8", np.nan, ()),
    ("fric_o", "f4", np.nan, ()),
    ("fric_c", "f4", np.nan, ()),
    ("material", "i2", -1, ()),
    ("fric_t", "f8", np.nan, ()),
    ("trav", "f4", np.nan, ()),
    ("trav_c", "f4", np.nan, ()),
    ("interp", "?", False, ()),
    # Slope known, friction not: O_trav uses TravParams.mu_default (improved mode).
    ("assumed", "?", False, ()),
)


def step_lethal(
    L: dict[str, npt.NDArray[Any]], w: Window, res: float, limit_m: float
) -> npt.NDArray[np.bool_]:
    """Cells of window ``w`` the robot cannot drive: the surface changes height by more
    than ``limit_m`` (m) inside the cell or across its edge to a 4-neighbour, beyond
    what the surface's slope explains (the physical truth's rule, measured;
    docs/DESIGN.md "Steps on the map").

    Inside: the cell's point range ``zmax - zmin`` less the rise of a plane over the
    cell's diagonal (``res sqrt 2 tan alpha``): the face runs through the cell. Across
    an edge: the neighbours' mean heights differ by more than ``limit_m`` plus the
    rise over one cell. The face then runs through one of the two cells or along
    their shared edge: a cell whose own range shows the step holds it, and its clean
    neighbour is not marked for it; where neither does, the face lies on the edge
    and both cells are lethal (the truth marks every cell a face touches).

    The slope that excuses a height change is the *least* nearby one, not the cell's
    own: a plane fitted over a step straddles the face, so the cells beside a kerb
    get a steep fitted slope that would explain the kerb away (measured on the
    paper arena: the ground cell beside a ramp's 0.24 m side face fitted 26 deg, its
    allowance 0.12 m, and the face went unseen). On a continuous slope every cell
    has the same slope, so the least is that slope: a 28 deg ramp stays no step.
    Inside a cell the least slope of its 3 x 3 neighbourhood is used, across an
    edge the lesser of the two. Unknown heights never make a step; an unknown slope
    counts as flat (no allowance). Pure numpy.
    """
    h, wd = L["zmean"].shape
    # Two rings of neighbours around the window: an edge test on the window's border
    # asks whether the cell beyond holds the face, whose 3 x 3 minimum reaches one more.
    i0, i1, j0, j1 = max(w.i0 - 2, 0), min(w.i1 + 2, h), max(w.j0 - 2, 0), min(w.j1 + 2, wd)
    z = L["zmean"][i0:i1, j0:j1].astype(np.float64)
    alpha = L["alpha"][i0:i1, j0:j1].astype(np.float64)
    tan_a = np.tan(np.nan_to_num(alpha, nan=0.0))
    rng = (L["zmax"][i0:i1, j0:j1] - L["zmin"][i0:i1, j0:j1]).astype(np.float64)
    hh, ww = z.shape
    # The least slope of each cell's 3 x 3 neighbourhood (cells with a known slope;
    # none known: flat). Edges of the array repeat their row / column.
    pad = np.pad(np.where(np.isfinite(alpha), tan_a, np.inf), 1, mode="edge")
    least = np.min(
        [pad[1 + di : 1 + di + hh, 1 + dj : 1 + dj + ww] for di in (-1, 0, 1) for dj in (-1, 0, 1)],
        axis=0,
    )
    least = np.where(np.isfinite(least), least, 0.0)
    with np.errstate(invalid="ignore"):
        holds = (rng - res * math.sqrt(2.0) * least) > limit_m  # the face runs inside
        out = holds.copy()
        for axis in (0, 1):
            dz = np.abs(np.diff(z, axis=axis))
            lo = np.delete(tan_a, -1, axis=axis)
            hi = np.delete(tan_a, 0, axis=axis)
            edge = (dz - res * np.minimum(lo, hi)) > limit_m
            first, second = np.delete(holds, -1, axis=axis), np.delete(holds, 0, axis=axis)
            if axis == 0:
                out[:-1] |= edge & ~second
                out[1:] |= edge & ~first
            else:
                out[:, :-1] |= edge & ~second
                out[:, 1:] |= edge & ~first
    inside: npt.NDArray[np.bool_] = out[w.i0 - i0 : w.i1 - i0, w.j0 - j0 : w.j1 - j0]
    return inside


def _beside_lethal(
    trav: npt.NDArray[np.float32], measured: npt.NDArray[np.bool_], w: Window
) -> npt.NDArray[np.bool_]:
    """(h, w) cells of window ``w`` with a measured lethal cell (O >= 100) in their
    3 x 3 neighbourhood (the map's edge: no cell beyond). Pure numpy."""
    h, wd = trav.shape
    i0, i1, j0, j1 = max(w.i0 - 1, 0), min(w.i1 + 1, h), max(w.j0 - 1, 0), min(w.j1 + 1, wd)
    with np.errstate(invalid="ignore"):
        lethal = np.pad(measured[i0:i1, j0:j1] & (trav[i0:i1, j0:j1] >= 100.0), 1)
    hh, ww = i1 - i0, j1 - j0
    near = np.zeros((hh, ww), dtype=np.bool_)
    for di in (0, 1, 2):
        for dj in (0, 1, 2):
            near |= lethal[di : di + hh, dj : dj + ww]
    out: npt.NDArray[np.bool_] = near[w.i0 - i0 : w.i1 - i0, w.j0 - j0 : w.j1 - j0]
    return out


class TerrainMap:
    """All layers of the map, grown as data arrives; see docs/DESIGN.md for the table."""

    def __init__(
        self,
        params: MapParams | None = None,
        *,
        store: TileStore | None = None,
        defer_fits: bool = False,
    ) -> None:
        """store: where tiles that leave the resident window go (default: memory;
        ``service.store.tiles.DiskTileStore`` bounds the process's memory).

        defer_fits: refit the slope of the cells scans touched only when a layer
        is next read (:meth:`fit_pending`), in one pass over their union, instead
        of after every scan. The layers then read the same, bit for bit (a cell's
        fit depends only on its neighbourhood's moments, which only scans change;
        tests/test_terrain_map_defer.py), for a fraction of the fits when scans
        overlap: the bag mapper's choice, where nothing reads the slope between
        fusion passes. ``serve`` fits every scan, so each grid it publishes is the
        scan's."""
        self.params = params or MapParams()
        p = self.params
        self.grid = TiledGrid(
            resolution=p.resolution,
            tile_cells=p.tile_cells,
            max_extent_m=p.max_extent_m,
            max_resident_mb=p.max_resident_mb,
            frame=p.frame,
        )
        if store is not None:
            self.grid.store = store
        for name, dtype, fill, channels in LAYERS:
            # vblock indexes the vertical filter's in-process memory: not stored.
            self.grid.add_layer(name, dtype, fill, channels, stored=name != "vblock")
        self._vertical = VerticalFilter(p.vertical) if p.vertical is not None else None
        self._dirty = Window.none()
        self._defer_fits = defer_fits
        # Deferred fits: each scan's refit window and stamp, in scan order.
        self._pending_fits: list[tuple[Window, float]] = []
        self.scans = 0
        self.frames = 0
        #: CPU time (s, of the calling thread) spent per stage: ``transform`` (sensor
        #: to world, range gate), ``geometry`` (vertical filter, moments, plane fit),
        #: ``fusion`` (friction fusion, eqs. 4-10), ``traversability`` (eqs. 11-18 and
        #: the step rule). For profiles (``travmap bench bag``); two clock reads a stage.
        self.cpu: dict[str, float] = dict.fromkeys(
            ("transform", "geometry", "fusion", "traversability"), 0.0
        )

    @property
    def spec(self) -> GridSpec | None:
        return self.grid.spec

    @property
    def layers(self) -> dict[str, npt.NDArray[Any]]:
        """Every layer, the slope fitted up to the last scan (deferred fits run first)."""
        self.fit_pending()
        return self.grid.layers

    @property
    def fits_pending(self) -> int:
        """Scans whose slope refit waits for the next read (``defer_fits``)."""
        return len(self._pending_fits)

    def fit_pending(self) -> None:
        """Run the deferred slope refits (``defer_fits``): one fit over the union of the
        waiting scans' windows, with each cell's stamp the last scan's that touched it."""
        if not self._pending_fits:
            return
        c0 = time.thread_time()
        scans, self._pending_fits = self._pending_fits, []
        window = Window.none()
        for w, _ in scans:
            window = window.union(w)
        self._fit(window, scans)
        self.cpu["geometry"] += time.thread_time() - c0

    def _fit(self, window: Window, scans: list[tuple[Window, float]]) -> None:
        """Refit alpha, step and roughness over ``window``, then zmean and the stamps."""
        spec = self.grid.spec
        assert spec is not None
        L = self.grid.layers
        fit = fit_slope(
            L["moments"],
            L["zmin"],
            L["zmax"],
            window,
            self.params.slope,
            resolution=spec.resolution,
            normals=False,  # the map keeps alpha, step and roughness only
        )
        s = window.slices
        L["alpha"][s] = fit.alpha
        L["step"][s] = fit.step
        L["rough"][s] = fit.rough
        if len(scans) == 1 and scans[0][0] == window:
            # zmean = m_z / n and the slope stamp of the fitted cells, in one pass.
            finish_refit(
                L["moments"], fit.alpha, L["zmean"], L["slope_t"], window, stamp_s=scans[0][1]
            )
        else:
            finish_refits(L["moments"], fit.alpha, L["zmean"], L["slope_t"], window, scans)

    def _ensure(self, xy_min: tuple[float, float], xy_max: tuple[float, float]) -> None:
        if (self._pending_fits or not self._dirty.empty) and self.grid.would_move(xy_min, xy_max):
            # The waiting fit windows are in the cells of the grid as it is now.
            self.fit_pending()
            # Tiles go to the store as they are: cells still waiting for fusion (a
            # caller fusing at its own rate) get their traversability first, or a
            # stored tile would keep it stale (the window stays dirty to publish).
            self.settle()
        evicted = self.grid.evictions
        di, dj = self.grid.ensure(xy_min, xy_max)
        if self.grid.evictions != evicted and self._vertical is not None:
            # Cells that left for the store drop their vertical-filter memory.
            self._vertical.compact(self.grid.layers["vblock"])
        if (di, dj) != (0, 0) and not self._dirty.empty:
            # After a slide part of the dirty window may have left for the store.
            d = self._dirty.shifted(di, dj)
            h, w = self.grid.spec.shape if self.grid.spec is not None else (0, 0)
            i0, i1 = max(0, d.i0), min(h, d.i1)
            j0, j1 = max(0, d.j0), min(w, d.j1)
            self._dirty = Window(i0, i1, j0, j1) if i0 < i1 and j0 < j1 else Window.none()

    def local_window(
        self, center_xy: tuple[float, float], radius_m: float, names: list[str] | None = None
    ) -> LayerWindow:
        """A copy of layers ``names`` (default all) over the square of half-side
        ``radius_m`` (m) around ``center_xy`` (world): the rolling window to publish
        at sensor rate (Nav2's local costmap); also serves global windows, which
        may reach into stored tiles (read from the store)."""
        if not (math.isfinite(radius_m) and radius_m > 0):
            msg = f"radius_m must be a finite number > 0 m, got {radius_m!r}"
            raise ValueError(msg)
        x, y = center_xy
        self.fit_pending()
        return self.grid.read_window(
            (x - radius_m, y - radius_m), (x + radius_m, y + radius_m), names
        )

    def tile_stats(self) -> TileStats:
        """Resident and stored tiles and their bytes, for health."""
        return self.grid.stats()

    def _mark(self, w: Window) -> None:
        self._dirty = self._dirty.union(w)

    def integrate_scan(
        self,
        points_s: npt.NDArray[Any],
        T_w_s: npt.NDArray[np.float64],
        stamp_s: float,
        *,
        min_range: float = 0.0,
        max_range: float = math.inf,
    ) -> Window:
        """Add one scan (sensor frame, metres; ``T_w_s`` sensor -> world) and refit the
        slope of the touched cells. Points outside ``[min_range, max_range]`` of the
        sensor are dropped."""
        if points_s.ndim != 2 or points_s.shape[0] == 0:
            msg = f"scan must be a non-empty (N, 3) array, got shape {points_s.shape}"
            raise ValueError(msg)
        c0 = time.thread_time()
        points_w, box = sensor_to_world(points_s, T_w_s, min_range=min_range, max_range=max_range)
        c1 = time.thread_time()
        self.cpu["transform"] += c1 - c0
        try:
            return self._integrate_world(points_w, box, stamp_s)
        finally:
            self.cpu["geometry"] += time.thread_time() - c1

    def _integrate_world(
        self,
        points_w: npt.NDArray[np.float64],
        box: tuple[float, float, float, float] | None,
        stamp_s: float,
    ) -> Window:
        """integrate_scan after the transform: world points (m) and their xy box."""
        if box is None:
            return Window.none()
        self._ensure((box[0], box[1]), (box[2], box[3]))
        spec = self.grid.spec
        assert spec is not None
        L = self.grid.layers
        surface = points_w
        vert = None
        if self._vertical is not None:
            vert = self._vertical.mark(points_w, spec, L["zmin"], L["zmax"], L["vblock"])
            if vert.any():
                surface = rows_without(points_w, vert)
        touched = accumulate_moments(
            L["moments"],
            L["zmin"],
            L["zmax"],
            spec,
            surface,
            max_weight=self.params.slope.max_weight,
            assume_finite=True,  # sensor_to_world raised on any non-finite point
        )
        if vert is not None and vert.any():
            # Faces stay out of the planes but not out of the height range: the
            # step layer still reports them.
            fold_heights(L["zmin"], L["zmax"], spec, points_w[vert])
        if touched.empty:
            return touched
        window = touched.grow(self.params.slope.neighbour_radius, spec.shape)
        if self._defer_fits:
            self._pending_fits.append((window, stamp_s))
        else:
            self._fit(window, [(window, stamp_s)])
        self.scans += 1
        self._mark(window)
        return window

    def integrate_friction(
        self,
        *,
        masks: npt.NDArray[np.bool_],
        confidences: npt.NDArray[np.float32],
        material_ids: npt.NDArray[np.int64],
        mu: npt.NDArray[np.float64],
        depth: npt.NDArray[np.float32],
        intrinsics: CameraIntrinsics,
        T_w_c: npt.NDArray[np.float64],
        stamp_s: float,
    ) -> Window:
        """Project one frame's masks (K,H,W) and fuse them (eqs. 4-10)."""
        spec, surface = self.begin_friction(T_w_c)
        obs = project_masks(
            masks, confidences, depth, intrinsics, T_w_c, spec, self.params.friction,
            surface_z=surface,
        )  # fmt: skip
        return self.end_friction(spec, obs, mu=mu, material_ids=material_ids, stamp_s=stamp_s)

    def begin_friction(
        self, T_w_c: npt.NDArray[np.float64]
    ) -> tuple[GridSpec, npt.NDArray[np.float32] | None]:
        """Cover the camera's reach; the grid and surface layer a projection reads.

        The projection (``project_masks`` with these) is pure and may run while
        other calls change the map; ``end_friction`` takes its observation
        against this ``spec`` and re-bases it if the map moved meanwhile.
        """
        d = self.params.friction.d_max
        cam = T_w_c[:3, 3]
        self._ensure((float(cam[0] - d), float(cam[1] - d)), (float(cam[0] + d), float(cam[1] + d)))
        self.fit_pending()  # the surface check reads zmean
        spec = self.grid.spec
        assert spec is not None
        # The LiDAR's surface height tells which pixels lie on a drivable surface.
        surface = self.grid.layers["zmean"] if self.params.surface_check else None
        return spec, surface

    def end_friction(
        self,
        spec: GridSpec,
        obs: FrictionObservation,
        *,
        mu: npt.NDArray[np.float64],
        material_ids: npt.NDArray[np.int64],
        stamp_s: float,
    ) -> Window:
        """Fuse an observation projected against ``spec`` (from ``begin_friction``)."""
        c0 = time.thread_time()
        obs = self._rebase(spec, obs)
        L = self.grid.layers
        window = fuse_friction(
            L["fric_o"],
            L["fric_c"],
            L["material"],
            L["fric_t"],
            obs,
            np.asarray(mu, dtype=np.float64),
            np.asarray(material_ids, dtype=np.int64),
            stamp_s,
            self.params.friction,
        )
        self.frames += 1
        self._mark(window)
        self.cpu["fusion"] += time.thread_time() - c0
        return window

    def _rebase(self, spec: GridSpec, obs: FrictionObservation) -> FrictionObservation:
        """The observation in the current grid's cells (dropping cells that left it)."""
        now = self.grid.spec
        assert now is not None
        if now == spec or obs.size == 0:
            return obs
        di, dj = now.offset_of(spec)
        i, j = obs.cell_i + di, obs.cell_j + dj
        keep = (i >= 0) & (i < now.height) & (j >= 0) & (j < now.width)
        i, j = i[keep], j[keep]
        window = (
            Window(int(i.min()), int(i.max()) + 1, int(j.min()), int(j.max()) + 1)
            if keep.any()
            else Window.none()
        )
        return replace(
            obs, cell_i=i, cell_j=j, material=obs.material[keep],
            confidence=obs.confidence[keep], pixels=obs.pixels[keep], window=window,
        )  # fmt: skip

    def restore(self, spec: GridSpec, layers: dict[str, npt.NDArray[Any]], *, scans: int) -> Window:
        """Put back a snapshot's layers; the whole map is dirty (fusion republishes it)."""
        self._pending_fits = []  # their windows were cells of the grid replaced here
        self.grid.restore(spec, layers)
        self.scans = scans
        self._dirty = Window.full(spec.shape)
        return self._dirty

    def take_dirty(self) -> Window:
        w, self._dirty = self._dirty, Window.none()
        return w

    def settle(self) -> None:
        """Bring the derived layers (traversability, interpolation) up to date with what
        the scans and frames wrote, keeping the window dirty so fusion still publishes it:
        a snapshot taken now restores to the same map, cell for cell."""
        pending = self._dirty
        if not pending.empty:
            self.update_traversability(pending)

    def update_traversability(self, window: Window) -> Window:
        """Recompute O_trav (and interpolation) over ``window``; returns what changed."""
        self.fit_pending()  # its own CPU goes to "geometry"
        c0 = time.thread_time()
        try:
            return self._update_traversability(window)
        finally:
            self.cpu["traversability"] += time.thread_time() - c0

    def _update_traversability(self, window: Window) -> Window:
        spec = self.grid.spec
        if spec is None or window.empty:
            return Window.none()
        L = self.grid.layers
        r = self.params.interp_radius if self.params.interpolation else 0
        # Interpolated cells depend on measured cells up to r away.
        w = window.grow(r, spec.shape)
        s = w.slices
        trav, conf = compute_traversability(
            L["alpha"], L["fric_o"], L["fric_c"], w, self.params.trav
        )
        step_limit = self.params.trav.step_lethal_m
        stepped = None
        if step_limit is not None:
            # A step the robot cannot drive over is lethal, known slope or not (a face
            # often has no plane to fit); the cell is then measured, not interpolated.
            # step_lethal's rule, compiled (tests/test_map_kernels.py: the same cells)
            stepped = step_lethal_fast(L, w, spec.resolution, step_limit)
            trav[stepped] = 100.0
            conf[stepped] = np.where(np.isfinite(conf[stepped]), conf[stepped], 0.5)
        L["trav"][s] = trav
        L["trav_c"][s] = conf
        # Where the kernel fell back to the assumed mu (none when mu_default is None).
        L["assumed"][s] = np.isnan(L["fric_o"][s]) & np.isfinite(trav)
        if stepped is not None:
            L["assumed"][s] &= ~stepped
        L["interp"][s] = False
        if self.params.interpolation:
            # Interpolated cells outside the window still hold values: they are not measured.
            measured = np.isfinite(L["trav"]) & ~L["interp"]
            res = interpolate(L["trav"], L["trav_c"], measured, w, radius=r)
            rs = res.window.slices
            fill = res.interp_mask
            if not self.params.interp_beside_lethal:
                fill = fill & ~_beside_lethal(L["trav"], measured, res.window)
            L["trav"][rs][fill] = res.values[fill]
            L["trav_c"][rs][fill] = res.confidence[fill]
            L["interp"][rs] = fill
        return w

    def mu_layer(self) -> npt.NDArray[np.float32]:
        return friction_mu(self.grid.layers["fric_o"], self.params.friction.mu_max).astype(
            np.float32
        )

    def ground_under(
        self, x: float, y: float, forward_xy: tuple[float, float], *, reach_m: float = 0.5
    ) -> tuple[int, float]:
        """The material id under world point (x, y) (m) and the ground's pitch along
        ``forward_xy`` (a horizontal direction, world frame), rad, + rising ahead.

        The pitch is the mean height ``reach_m`` ahead minus ``reach_m`` behind,
        over the distance (the map's surface, not the robot's pose, so the two
        can check each other). (-1, nan) off the map; nan where either height
        is unknown.
        """
        spec = self.grid.spec
        if spec is None:
            return -1, math.nan
        self.fit_pending()
        L = self.grid.layers
        fx, fy = forward_xy
        n = math.hypot(fx, fy)
        if n < 1e-9:
            return -1, math.nan
        fx, fy = fx / n, fy / n
        pts = np.array(
            [[x, y], [x + reach_m * fx, y + reach_m * fy], [x - reach_m * fx, y - reach_m * fy]]
        )
        i, j = spec.world_to_cell(pts)
        inside = spec.contains(i, j)
        if not inside[0]:
            return -1, math.nan
        material = int(L["material"][i[0], j[0]])
        if not (inside[1] and inside[2]):
            return material, math.nan
        dz = float(L["zmean"][i[1], j[1]]) - float(L["zmean"][i[2], j[2]])
        # A cell's mean height belongs to its centre, not to the point asked for: the
        # run is the centres' distance along the heading (up to a cell off 2 reach_m).
        cx, cy = spec.cell_center(i[1:], j[1:])
        run = float((cx[0] - cx[1]) * fx + (cy[0] - cy[1]) * fy)
        if not math.isfinite(dz) or run < reach_m:
            return material, math.nan
        return material, math.atan2(dz, run)

    def materials_along(
        self, x: float, y: float, forward_xy: tuple[float, float], offsets_m: tuple[float, ...]
    ) -> list[int]:
        """The material ids at ``offsets_m`` (m, + ahead) from world point (x, y) along
        the horizontal direction ``forward_xy``; -1 off the map or unknown.

        What the wheels stand on, ahead of and behind the base origin (the slip
        pipeline's check that a window's traction came from one material).
        """
        spec = self.grid.spec
        fx, fy = forward_xy
        n = math.hypot(fx, fy)
        if spec is None or n < 1e-9:
            return [-1] * len(offsets_m)
        fx, fy = fx / n, fy / n
        pts = np.array([[x + d * fx, y + d * fy] for d in offsets_m]).reshape(-1, 2)
        i, j = spec.world_to_cell(pts)
        inside = spec.contains(i, j)
        mat = self.grid.layers["material"]
        return [int(mat[a, b]) if ok else -1 for a, b, ok in zip(i, j, inside, strict=True)]

    def set_material_mu(self, material_id: int, mu: float) -> Window:
        """Give every resident cell of ``material_id`` the friction ``mu`` (learnt from
        wheel slip); the changed cells' window, marked dirty for fusion.

        Tiles already evicted to the store keep the mu they had; they take the
        new one when friction is next fused there.
        """
        if self.grid.spec is None:
            return Window.none()
        L = self.grid.layers
        hit = L["material"] == material_id
        if not hit.any():
            return Window.none()
        L["fric_o"][hit] = friction_occupancy(mu, self.params.friction.mu_max)
        ii, jj = np.nonzero(hit)
        w = Window(int(ii.min()), int(ii.max()) + 1, int(jj.min()), int(jj.max()) + 1)
        self._mark(w)
        return w

    def explain(self, x: float, y: float, now_s: float, names: dict[int, str]) -> CellExplanation:
        spec = self.grid.spec
        if spec is None:
            msg = "the map is empty"
            raise ValueError(msg)
        return explain_cell(self.layers, spec, x, y, now_s, names, params=self.params.trav)
