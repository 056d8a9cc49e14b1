"""One quaternion helper (schemas/messages.py): the pose buffer and the sim recorder use it.

service/runtime/poses.py (slerp between poses) and workers/sim/record.py (the recorded
tf) once had their own Shepperd conversions; they now return exactly what
``matrix_to_quaternion`` returns, including at the 180-degree rotations
where the trace is -1.
"""

from __future__ import annotations

import math

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from schemas.messages import matrix_to_quaternion, quaternion_to_matrix
from service.runtime.poses import matrix_from_quat, quat_from_matrix
from workers.sim.record import quaternion_xyzw

quaternions = st.tuples(*[st.floats(-1.0, 1.0, allow_nan=False)] * 4).filter(
    lambda q: math.hypot(*q) > 1e-3
)


@settings(max_examples=100, deadline=None)
@given(quaternions)
def test_every_caller_gets_the_same_quaternion(q: tuple[float, float, float, float]) -> None:
    r = matrix_from_quat(np.array(q))
    want = matrix_to_quaternion(r)
    assert want[3] >= 0
    np.testing.assert_array_equal(quat_from_matrix(r), want)
    assert quaternion_xyzw(r) == tuple(want.tolist())
    np.testing.assert_allclose(quaternion_to_matrix(want), r, atol=1e-12)


def test_half_turns() -> None:
    for axis in range(3):
        r = -np.eye(3)
        r[axis, axis] = 1.0
        want = np.zeros(4)
        want[axis] = 1.0
        np.testing.assert_allclose(np.abs(quat_from_matrix(r)), want, atol=1e-12)
        np.testing.assert_allclose(np.abs(quaternion_xyzw(r)), want, atol=1e-12)
