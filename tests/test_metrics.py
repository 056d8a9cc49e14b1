"""Map metrics (eq. 19) and coverage."""

from __future__ import annotations

import math

import numpy as np
import pytest

from workers.metrics import coverage_pct, mae, rmse

NAN = math.nan


def test_rmse_and_mae_over_cells_known_in_both() -> None:
    est = np.array([[10.0, 20.0], [NAN, 7.0]])
    gt = np.array([[13.0, 16.0], [5.0, NAN]])
    # Known in both: (0, 0) and (0, 1); errors -3 and +4.
    # RMSE = sqrt((9 + 16) / 2) = sqrt(12.5); MAE = (3 + 4) / 2 = 3.5.
    assert rmse(est, gt) == pytest.approx(math.sqrt(12.5))
    assert mae(est, gt) == pytest.approx(3.5)
    mask = np.array([[False, True], [True, True]])
    assert rmse(est, gt, mask) == pytest.approx(4.0)


def test_rmse_rejects_empty_overlap_and_shape_mismatch() -> None:
    with pytest.raises(ValueError, match="no cell known in both"):
        rmse(np.array([NAN, 1.0]), np.array([2.0, NAN]))
    with pytest.raises(ValueError, match="no cell known in both"):
        rmse(np.ones(2), np.ones(2), np.zeros(2, bool))
    with pytest.raises(ValueError, match="shape"):
        rmse(np.ones(3), np.ones(2))
    with pytest.raises(ValueError, match="mask"):
        rmse(np.ones(2), np.ones(2), np.ones(2, np.uint8))
    with pytest.raises(ValueError, match="infinite"):
        mae(np.array([np.inf]), np.array([1.0]))


def test_coverage_pct() -> None:
    est = np.array([[1.0, NAN, 3.0], [4.0, NAN, NAN]])
    aoi = np.array([[True, True, False], [True, True, False]])
    # aoi has 4 cells; est knows (0, 0) and (1, 0) of them: 50 %.
    assert coverage_pct(est, aoi) == pytest.approx(50.0)
    assert coverage_pct(np.ones((2, 3)), aoi) == pytest.approx(100.0)
    with pytest.raises(ValueError, match="no cells"):
        coverage_pct(est, np.zeros((2, 3), bool))
    with pytest.raises(ValueError, match="shape"):
        coverage_pct(est, aoi[:1])
    with pytest.raises(ValueError, match="bool"):
        coverage_pct(est, aoi.astype(int))


def test_rmse_of_identical_maps_is_zero_and_symmetric() -> None:
    rng = np.random.default_rng(3)
    a = rng.uniform(0, 100, (8, 8))
    b = rng.uniform(0, 100, (8, 8))
    assert rmse(a, a) == 0.0
    assert rmse(a, b) == pytest.approx(rmse(b, a))
    assert rmse(a, b) >= mae(a, b)
