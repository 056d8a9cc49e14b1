"""Scoring a run's final published maps against the scene's ground truth.

One definition of the metrics for every command: this calls the scoring of
``travmap demo`` (:func:`service.scoring.score_maps`, METHOD.md §7), so an
experiment's numbers and a real-time demo's are the same quantities: RMSE
(eq. 19) against the paper's truth and the physical one (``rmse_defs`` says
which cells each covers), ramp coverage with and without the cells costed
from an assumed mu, slope MAE and mu MAE.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np
import numpy.typing as npt

from schemas.messages import GridMap
from workers.sim.scene import Scene

__all__ = ["score_maps"]

F64 = npt.NDArray[np.float64]


def score_maps(
    scene: Scene,
    trav: GridMap | None,
    slope: GridMap | None,
    friction: GridMap | None,
) -> tuple[dict[str, Any], dict[str, F64]]:
    """Metrics of the final maps and the aligned layers (``est``, ``gt``, ``mu``, ...).

    A metric without cells to compute it on is None.
    """
    from service.scoring import score_maps as score

    metrics, layers = score(scene, trav, slope, friction)
    for k, v in list(metrics.items()):
        if isinstance(v, float) and not math.isfinite(v):
            metrics[k] = None
    return metrics, layers
