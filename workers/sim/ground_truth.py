"""Ground truth on a scene's grid: true slope, friction, material and O_trav per cell.

Values are the analytic surface at each cell's centre (``GridSpec`` cell
centres), so a cell whose centre lies on a ramp's top face carries exactly
that ramp's slope and material. The ramp mask (cells whose centre is on a
ramp top) is the area of interest of the coverage metric (METHOD section 7).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

from schemas.grid import GridSpec
from workers.sim.scene import Scene
from workers.sim.terrain import NO_RAMP, Terrain

__all__ = ["GroundTruth", "ground_truth", "trav_occupancy"]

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
    trav: O_trav in [0, 100]. height: surface height at the centre, m.
    ramp: ramp index, ``NO_RAMP`` (-1) on the bare ground.
    """

    spec: GridSpec
    alpha: F64
    mu: F64
    material: npt.NDArray[np.int16]
    trav: F64
    height: F64
    ramp: npt.NDArray[np.int16]

    @property
    def ramp_mask(self) -> npt.NDArray[np.bool_]:
        """Cells whose centre is on a ramp's top face: the coverage area of interest."""
        out: npt.NDArray[np.bool_] = self.ramp != NO_RAMP
        return out


def ground_truth(scene: Scene, spec: GridSpec | None = None) -> GroundTruth:
    """The scene's true layers on ``spec`` (default: ``scene.grid_spec()``)."""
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
    )
