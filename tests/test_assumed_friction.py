"""Assumed-friction cells: slope known, friction not -> a cost from a conservative mu, marked."""

from __future__ import annotations

import numpy as np
import pytest

from service.pipelines.context import map_params_from_config
from service.runtime.config import ConfigError, ServiceConfig
from workers.friction import CameraIntrinsics
from workers.terrain_map import TerrainMap
from workers.traversability import trav_occupancy


def _ground_scan(n: int = 4000, seed: int = 0) -> np.ndarray:
    """Flat ground 1 m below the sensor, a 6 m square around it (sensor frame)."""
    rng = np.random.default_rng(seed)
    xy = rng.uniform(-3.0, 3.0, (n, 2))
    return np.column_stack([xy, np.full(n, -1.0) + rng.normal(0, 0.003, n)])


def _map(mode: str, **trav: object) -> TerrainMap:
    cfg = ServiceConfig().replace(service={"mode": mode}, trav={"interpolation": False, **trav})
    return TerrainMap(map_params_from_config(cfg))


def _scan(m: TerrainMap) -> None:
    T = np.eye(4)
    T[2, 3] = 1.0
    m.integrate_scan(_ground_scan(), T, 0.0)


def _look_down(m: TerrainMap) -> None:
    """The camera sees a small patch below the sensor as concrete (mu 0.75)."""
    intr = CameraIntrinsics(fx=50.0, fy=50.0, cx=31.5, cy=23.5, width=64, height=48)
    T_c = np.eye(4)
    T_c[:3, :3] = np.diag([1.0, -1.0, -1.0])
    T_c[2, 3] = 1.0
    m.integrate_friction(
        masks=np.ones((1, 48, 64), bool), confidences=np.array([0.9], np.float32),
        material_ids=np.array([0]), mu=np.array([0.75]), depth=np.ones((48, 64), np.float32),
        intrinsics=intr, T_w_c=T_c, stamp_s=0.0,
    )  # fmt: skip


def test_improved_mode_costs_slope_only_cells_with_the_assumed_mu_and_marks_them() -> None:
    m = _map("improved", mu_assumed=0.4)
    _scan(m)
    _look_down(m)
    m.update_traversability(m.take_dirty())
    L = m.layers
    slope = np.isfinite(L["alpha"])
    friction = np.isfinite(L["fric_o"])
    assumed = L["assumed"]
    assert slope.sum() > 300
    assert friction.any()
    # Everywhere slope is known, a cost is published; friction decides where known.
    assert np.isfinite(L["trav"][slope]).all()
    assert (assumed == (slope & ~friction)).all()
    expected = trav_occupancy(0.4, L["alpha"][assumed].astype(np.float64))
    assert np.allclose(L["trav"][assumed], expected, atol=1e-3)
    assert np.all(L["trav_c"][assumed] == pytest.approx(0.1))
    # Conservative: on flat ground mu 0.4 costs more than the concrete seen (0.75).
    assert L["trav"][assumed].mean() > L["trav"][friction & slope].mean()


def test_paper_mode_keeps_the_papers_rule() -> None:
    m = _map("paper", mu_assumed=0.4)
    _scan(m)
    m.update_traversability(m.take_dirty())
    L = m.layers
    assert np.isfinite(L["alpha"]).sum() > 300
    assert not np.isfinite(L["trav"]).any()  # no friction anywhere: no cost
    assert not L["assumed"].any()


def test_unset_mu_assumed_leaves_slope_only_cells_unknown() -> None:
    m = _map("improved", mu_assumed=None)
    _scan(m)
    m.update_traversability(m.take_dirty())
    assert not np.isfinite(m.layers["trav"]).any()


def test_the_explanation_says_the_friction_was_assumed() -> None:
    m = _map("improved", mu_assumed=0.4)
    _scan(m)
    _look_down(m)
    m.update_traversability(m.take_dirty())
    far = m.explain(2.5, 2.5, 1.0, {0: "concrete"})
    assert far.source == "assumed"
    assert far.mu is None  # no friction measured there
    assert far.mu_assumed == pytest.approx(0.4)
    near = m.explain(0.0, 0.0, 1.0, {0: "concrete"})
    assert near.source == "measured"
    assert near.mu_assumed is None
    assert near.material == "concrete"


def test_mu_assumed_is_validated() -> None:
    with pytest.raises(ConfigError, match="mu_assumed"):
        ServiceConfig().replace(trav={"mu_assumed": 2.0})  # above friction.mu_max
    with pytest.raises(ConfigError, match="mu_assumed"):
        ServiceConfig().replace(trav={"mu_assumed": -0.1})
