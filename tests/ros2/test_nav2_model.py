"""The StaticLayer model against what navigation2's source says, case by case (no network).

Each case is a behaviour of ``static_layer.cpp`` / ``layered_costmap.cpp``
(jazzy) that the live-stream test relies on; the messages are rosbags
objects as rmw_zenoh would deliver them, encoded by our own CDR writers.
"""

from __future__ import annotations

import dataclasses
from typing import Any

import numpy as np
from rosbags.typesys import Stores, get_types_from_msg, get_typestore

from schemas.grid import GridSpec
from service.ros2.occupancy import occupancy_grid_cdr, occupancy_update_cdr
from tests.ros2.nav2_static_layer import (
    FREE_SPACE,
    LETHAL_OBSTACLE,
    NO_INFORMATION,
    LayeredCostmap,
    Params,
    interpret,
)
from tests.ros2.test_ros2_out import OCC, UPD, UPDATE_MSG

STORE = get_typestore(Stores.ROS2_JAZZY)
STORE.register(get_types_from_msg(UPDATE_MSG, UPD))
SPEC = GridSpec(origin_x=-1.0, origin_y=2.0, resolution=0.5, width=6, height=4)


def grid(values: np.ndarray, spec: GridSpec = SPEC, frame: str = "map") -> Any:
    return STORE.deserialize_cdr(
        occupancy_grid_cdr(values.astype(np.int8), spec, stamp_ns=1, frame=frame), OCC
    )


def update(values: np.ndarray, x: int, y: int, frame: str = "map") -> Any:
    cdr = occupancy_update_cdr(values.astype(np.int8), x=x, y=y, stamp_ns=2, frame=frame)
    return STORE.deserialize_cdr(cdr, UPD)


def test_interpret_value_as_static_layer_cpp() -> None:
    v = np.array([-1, 0, 1, 50, 99, 100, -2], np.int8)
    # Defaults (costmap_2d_ros.cpp): trinary, unknown not tracked, lethal at 100.
    assert interpret(v, Params()).tolist() == [0, 0, 0, 0, 0, 254, 254]
    # deploy/nav2: trinary_costmap false, track_unknown_space true (README's table).
    graded = Params(trinary_costmap=False, track_unknown_space=True)
    assert interpret(v, graded).tolist() == [255, 0, 2, 127, 251, 254, 254]
    # lethal_cost_threshold 50: 50 and up lethal, below scaled by 254 / 50.
    low = Params(trinary_costmap=False, lethal_cost_threshold=50)
    assert interpret(v, low).tolist() == [0, 0, 5, 254, 254, 254, 254]
    # Bounds enforced (getParameters): 150 -> 100.
    assert interpret(v, Params(lethal_cost_threshold=150)).tolist()[5] == LETHAL_OBSTACLE


def test_the_first_map_applies_at_once_later_ones_at_the_next_cycle() -> None:
    p = Params(trinary_costmap=False)
    lc = LayeredCostmap(p)
    first = np.full(SPEC.shape, 10)
    lc.layer.incoming_map(grid(first))
    # processMap in incomingMap: the layer has it, the master is resized (locked) to it.
    assert lc.size_locked
    assert (lc.master.size_x, lc.master.size_y) == (6, 4)
    np.testing.assert_array_equal(lc.layer.costmap, interpret(first, p))
    lc.update_map()
    np.testing.assert_array_equal(lc.master.costmap, interpret(first, p))

    second = np.full(SPEC.shape, 20)
    lc.layer.incoming_map(grid(second))  # buffered in map_buffer_
    np.testing.assert_array_equal(lc.layer.costmap, interpret(first, p))
    # An update now is pasted into the old grid ...
    lc.layer.incoming_update(update(np.full((2, 2), 90), x=1, y=1))
    assert lc.layer.costmap[1, 1] == interpret(np.array([90]), p)[0]
    # ... and the next cycle's updateBounds processes the buffered grid over it.
    lc.update_map()
    np.testing.assert_array_equal(lc.master.costmap, interpret(second, p))
    # The same update after the cycle sticks, in the cycle after.
    lc.layer.incoming_update(update(np.full((2, 2), 90), x=1, y=1))
    lc.update_map()
    assert lc.master.costmap[1:3, 1:3].tolist() == [[228, 228], [228, 228]]


def test_updates_outside_the_layer_or_in_another_frame_are_ignored() -> None:
    lc = LayeredCostmap(Params())
    lc.layer.incoming_map(grid(np.zeros(SPEC.shape)))
    lc.layer.incoming_update(update(np.full((2, 2), 100), x=5, y=0))  # x + width > 6
    lc.layer.incoming_update(update(np.full((2, 2), 100), x=0, y=0, frame="odom"))
    assert lc.layer.ignored_updates == 2
    lc.update_map()
    assert (lc.master.costmap == FREE_SPACE).all()


def test_a_map_of_another_extent_resizes_the_master_when_applied() -> None:
    p = Params(track_unknown_space=True)
    lc = LayeredCostmap(p)
    lc.layer.incoming_map(grid(np.zeros(SPEC.shape)))
    lc.update_map()
    big = GridSpec(origin_x=-3.0, origin_y=2.0, resolution=0.5, width=10, height=4)
    lc.layer.incoming_map(grid(np.full(big.shape, -1), big))
    # An update for the new extent before the cycle: outside the old layer, ignored.
    lc.layer.incoming_update(update(np.full((1, 1), 100), x=9, y=3))
    assert lc.layer.ignored_updates == 1
    lc.update_map()
    assert (lc.master.size_x, lc.master.origin_x) == (10, -3.0)
    assert (lc.master.costmap == NO_INFORMATION).all()


def test_use_maximum_keeps_the_higher_cost_and_skips_unknown() -> None:
    p = Params(use_maximum=True, track_unknown_space=True, trinary_costmap=False)
    lc = LayeredCostmap(p)
    values = np.zeros(SPEC.shape)
    values[0, 0] = -1
    values[0, 1] = 50
    lc.layer.incoming_map(grid(values))
    lc.update_map()
    # resetMap to 255 (track_unknown_space), then max: unknown cells stay 255.
    assert lc.master.costmap[0, 0] == NO_INFORMATION
    assert lc.master.costmap[0, 1] == 127
    assert lc.master.costmap[1, 1] == FREE_SPACE


def test_a_malformed_map_is_rejected() -> None:
    lc = LayeredCostmap(Params())
    m = grid(np.zeros(SPEC.shape))
    # validateMsg: an empty frame id; data not width x height.
    lc.layer.incoming_map(dataclasses.replace(m, header=dataclasses.replace(m.header, frame_id="")))
    lc.layer.incoming_map(dataclasses.replace(m, data=m.data[:-1]))
    assert lc.layer.rejected_maps == 2
    assert not lc.layer.map_received
    lc.update_map()
    assert lc.master.size_x == 0
