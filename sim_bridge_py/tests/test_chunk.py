from __future__ import annotations

import numpy as np

from sim_bridge_py.chunk import ChunkExecutor
from sim_bridge_py.transport.base import TrajectoryData
from sim_bridge_py.transport.cyclone import trajectory_from_lists

P = 100_000_000  # 10 Hz
NAMES = ["action_x", "action_y"]


def _validate(a: np.ndarray) -> str | None:
    if not np.all(np.isfinite(a)):
        return "NaN"
    if np.any(a < 0) or np.any(a > 512):
        return "outside bounds"
    return None


def _chunk(stamp: int, pts: list[list[float]], names: list[str] = NAMES) -> TrajectoryData:
    return trajectory_from_lists(stamp, names, pts, [i * P for i in range(len(pts))])


def test_points_execute_in_order_then_hold():
    ex = ChunkExecutor(NAMES, _validate, P)
    assert ex.action_at(0) is None
    assert ex.submit(_chunk(10 * P, [[1, 1], [2, 2], [3, 3]])) is None
    assert ex.action_at(9 * P) is None  # not due yet
    got = [ex.action_at(t * P + 3_000_000).tolist() for t in range(10, 13)]  # small jitter
    assert got == [[1, 1], [2, 2], [3, 3]]
    assert ex.action_at(13 * P) is None  # exhausted: hold still


def test_newer_chunk_replaces_rest_of_older_one():
    ex = ChunkExecutor(NAMES, _validate, P)
    ex.submit(_chunk(0, [[1, 0], [2, 0], [3, 0], [4, 0]]))
    assert ex.action_at(0).tolist() == [1, 0]
    ex.submit(_chunk(2 * P, [[10, 0], [11, 0], [12, 0]]))  # starts at t = 2
    assert ex.action_at(P).tolist() == [2, 0]  # still the old one
    assert ex.action_at(2 * P).tolist() == [10, 0]
    assert ex.action_at(3 * P).tolist() == [11, 0]
    # a late, older chunk is ignored
    ex.submit(_chunk(P, [[99, 0], [99, 0], [99, 0], [99, 0], [99, 0]]))
    assert ex.stats.ignored_old == 1
    assert ex.action_at(4 * P).tolist() == [12, 0]


def test_chunk_matched_by_stamp_skips_past_points():
    ex = ChunkExecutor(NAMES, _validate, P)
    ex.submit(_chunk(0, [[1, 0], [2, 0], [3, 0], [4, 0]]))
    # the chunk arrives late: at t = 2 the point due at t = 2 is executed
    assert ex.action_at(2 * P).tolist() == [3, 0]


def test_joint_names_may_be_permuted():
    ex = ChunkExecutor(NAMES, _validate, P)
    assert ex.submit(_chunk(0, [[5, 7]], names=["action_y", "action_x"])) is None
    assert ex.action_at(0).tolist() == [7, 5]


def test_bad_chunks_rejected_with_reason_and_current_kept():
    ex = ChunkExecutor(NAMES, _validate, P)
    ex.submit(_chunk(0, [[1, 1], [2, 2], [3, 3]]))
    assert "dimension" in ex.submit(trajectory_from_lists(P, NAMES, [[1, 2, 3]], [0]))
    assert "dimension" in ex.submit(trajectory_from_lists(P, NAMES, [[1, 2], [1]], [0, P]))
    assert "NaN" in ex.submit(_chunk(P, [[np.nan, 1]]))
    assert "bounds" in ex.submit(_chunk(P, [[600, 1]]))
    assert "match" in ex.submit(_chunk(P, [[1, 1]], names=["a", "b"]))
    assert "no points" in ex.submit(trajectory_from_lists(P, NAMES, [], []))
    assert "increasing" in ex.submit(trajectory_from_lists(P, NAMES, [[1, 1], [2, 2]], [0, 0]))
    assert ex.stats.rejected == 7
    assert ex.action_at(P).tolist() == [2, 2]
