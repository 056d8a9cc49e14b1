"""Ground truth on a scene's grid: true slope, friction, material and O_trav per cell.

Two truths (docs/DESIGN.md, "Two ground truths"):

* **the paper's** (``GroundTruth.trav``): the analytic surface at each
  cell's centre (``GridSpec`` cell centres) through the paper's equations,
  so a cell whose centre lies on a ramp's top face carries exactly that
  ramp's slope and material, and every other cell is flat ground (25 on
  concrete). The paper's Tables III-V are scored against it.
* **the physical one** (``GroundTruth.physical``, :func:`physical_truth`):
  the same, except that a cell is lethal (100) where a vertical face higher
  than the robot's step limit runs through it or along its edge
  (:mod:`workers.sim.steps`): the ramps' sides and high ends.

The ramp mask (cells whose centre is on a ramp top) is the area of interest
of the coverage metric (METHOD section 7).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

from schemas.grid import GridSpec
from workers.sim.scene import Scene
from workers.sim.steps import DEFAULT_STEP_LIMIT_M, step_cells
from workers.sim.terrain import NO_RAMP, Terrain

__all__ = [
    "DEFAULT_STEP_LIMIT_M",
    "LETHAL",
    "UNKNOWN",
    "GroundTruth",
    "ground_truth",
    "physical_truth",
    "trav_occupancy",
]

LETHAL = 100.0
"""O_trav of a cell the robot cannot enter."""
UNKNOWN = -1.0
"""Physical truth of a cell whose centre lies outside the scene's bounds (nothing known)."""

F64 = npt.NDArray[np.float64]


def trav_occupancy(mu: npt.ArrayLike, alpha: npt.ArrayLike) -> F64:
    """O_trav = clip(100 (1 - T), 0, 100) with T = mu cos(alpha) - sin(alpha) (METHOD section 4).

    Written out here rather than imported from workers.traversability so the
    ground truth does not depend on the code it is used to score.
    """
    mu_a = np.asarray(mu, dtype=np.float64)
    a = np.asarray(alpha, dtype=np.float64)
    out: F64 = np.clip(100.0 * (1.0 - (mu_a * np.cos(a) - np.sin(a))), 0.0, 100.0)
    return out


@dataclass(frozen=True, slots=True, kw_only=True)
class GroundTruth:
    """True layers on ``spec`` (all ``spec.shape``).

    alpha: slope, rad. mu: friction coefficient. material: material id.
    trav: the paper's truth, O_trav in [0, 100]. height: surface height at the centre, m.
    ramp: ramp index, ``NO_RAMP`` (-1) on the bare ground.
    step: cells a face higher than ``step_limit_m`` (m) passes through or borders.
    inside: cells whose centre lies within the scene's bounds.
    """

    spec: GridSpec
    alpha: F64
    mu: F64
    material: npt.NDArray[np.int16]
    trav: F64
    height: F64
    ramp: npt.NDArray[np.int16]
    step: npt.NDArray[np.bool_]
    inside: npt.NDArray[np.bool_]
    step_limit_m: float = DEFAULT_STEP_LIMIT_M

    @property
    def physical(self) -> F64:
        """The physical truth: ``trav`` with step cells lethal (100), ``UNKNOWN`` (-1) outside."""
        out: F64 = np.where(self.step, LETHAL, self.trav)
        out[~self.inside] = UNKNOWN
        return out

    @property
    def ramp_mask(self) -> npt.NDArray[np.bool_]:
        """Cells whose centre is on a ramp's top face: the coverage area of interest."""
        out: npt.NDArray[np.bool_] = self.ramp != NO_RAMP
        return out


def ground_truth(
    scene: Scene, spec: GridSpec | None = None, *, step_limit_m: float = DEFAULT_STEP_LIMIT_M
) -> GroundTruth:
    """The scene's true layers on ``spec`` (default: ``scene.grid_spec()``).

    step_limit_m: the robot's step limit, m (the physical truth's faces).
    """
    spec = scene.grid_spec() if spec is None else spec
    terrain = Terrain.from_scene(scene)
    x, y = spec.cell_centers()
    surf = terrain.surface(x, y)
    mu = np.asarray(scene.frictions, dtype=np.float64)[surf.material]
    return GroundTruth(
        spec=spec,
        alpha=surf.alpha,
        mu=mu,
        material=surf.material,
        trav=trav_occupancy(mu, surf.alpha),
        height=surf.z,
        ramp=surf.ramp,
        step=step_cells(scene, spec, step_limit_m),
        inside=_inside(scene, x, y),
        step_limit_m=step_limit_m,
    )


def _inside(scene: Scene, x: F64, y: F64) -> npt.NDArray[np.bool_]:
    (x0, y0), (x1, y1) = scene.bounds
    out: npt.NDArray[np.bool_] = (x >= x0) & (x <= x1) & (y >= y0) & (y <= y1)
    return out


def physical_truth(
    scene: Scene, grid_spec: GridSpec | None = None, step_limit_m: float = DEFAULT_STEP_LIMIT_M
) -> F64:
    """The physical ground truth, O_trav per cell of ``grid_spec`` (default: the scene's grid).

    100 (lethal) where a vertical face higher than ``step_limit_m`` (m)
    passes through the cell or along its edge; elsewhere the paper's
    equations on the surface under the cell's centre, in [0, 100]; -1 where
    the cell's centre is outside the scene's bounds. Rows along world +y,
    columns along +x, as every grid.

    Raises:
        ValueError: ``step_limit_m`` is negative or not finite.
    """
    return ground_truth(scene, grid_spec, step_limit_m=step_limit_m).physical
