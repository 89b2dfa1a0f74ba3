"""Receding-horizon execution of action chunks (trajectory_msgs/JointTrajectory).

A chunk's point i is due at `header.stamp + points[i].time_from_start`.  At control time `now` the
executor runs the first point of the current chunk whose due time is >= now - tolerance (tolerance =
half a control period by default).  A newer chunk (later header stamp) replaces the unexecuted rest of
the current one as soon as its first point is due; a chunk older than the current one is ignored.
Invalid chunks are rejected as a whole, with a reason, and leave the current chunk untouched.
"""

from __future__ import annotations

import logging
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from .arrays import FloatArray, IntArray
from .transport.base import TrajectoryData

log = logging.getLogger(__name__)


@dataclass
class _Chunk:
    stamp_ns: int
    times_ns: IntArray  # absolute due times (T,)
    actions: FloatArray  # (T, D) in the executor's action order
    frame_id: str = ""


@dataclass
class ChunkStats:
    received: int = 0
    accepted: int = 0
    rejected: int = 0
    ignored_old: int = 0
    executed_points: int = 0
    last_reject_reason: str = ""


class ChunkExecutor:
    def __init__(
        self,
        action_names: list[str],
        validate_action: Callable[[FloatArray], str | None],
        period_ns: int,
        tolerance_ns: int | None = None,
        logger: logging.Logger | None = None,
    ) -> None:
        self.action_names = list(action_names)
        self._validate_action = validate_action
        self.period_ns = int(period_ns)
        self.tolerance_ns = int(period_ns // 2 if tolerance_ns is None else tolerance_ns)
        self._log = logger or log
        self._current: _Chunk | None = None
        self._pending: list[_Chunk] = []  # accepted, first point not due yet (sorted by stamp)
        self.stats = ChunkStats()
        # (header stamp, frame_id) of the chunk the last `action_at` action came from; None: held
        self.last_executed: tuple[int, str] | None = None

    def reset(self) -> None:
        self._current = None
        self._pending = []
        self.last_executed = None

    def check(self, msg: TrajectoryData) -> tuple[FloatArray | None, str | None]:
        """(actions in executor order, None) or (None, rejection reason)."""
        names = list(msg.joint_names)
        if sorted(names) != sorted(self.action_names) or len(set(names)) != len(names):
            return None, f"joint_names {names} do not match the action dims {self.action_names}"
        if msg.positions.shape[0] == 0:
            return None, "chunk has no points"
        if msg.ragged or msg.positions.shape[1] != len(names):
            return None, f"points must have {len(names)} positions each (wrong dimension)"
        order = [names.index(n) for n in self.action_names]
        actions = np.asarray(msg.positions, dtype=np.float64)[:, order]
        t = np.asarray(msg.times_from_start_ns, dtype=np.int64)
        if np.any(t < 0):
            return None, "negative time_from_start"
        if np.any(np.diff(t) <= 0):
            return None, "time_from_start not strictly increasing"
        for i, a in enumerate(actions):
            reason = self._validate_action(a)
            if reason is not None:
                return None, f"point {i}: {reason}"
        return actions, None

    def submit(self, msg: TrajectoryData) -> str | None:
        """Accept a chunk; returns the rejection reason (logged) or None."""
        self.stats.received += 1
        actions, reason = self.check(msg)
        if reason is not None:
            self.stats.rejected += 1
            self.stats.last_reject_reason = reason
            self._log.warning("rejected action chunk (stamp %d ns): %s; holding still", msg.stamp_ns, reason)
            return reason
        assert actions is not None
        newest = max([c.stamp_ns for c in self._pending] + ([self._current.stamp_ns] if self._current else [-1]))
        if msg.stamp_ns <= newest:
            self.stats.ignored_old += 1
            self._log.info("ignored action chunk with stamp %d <= newest %d", msg.stamp_ns, newest)
            return None
        self.stats.accepted += 1
        self._pending.append(_Chunk(msg.stamp_ns, msg.point_times_ns(), actions, msg.frame_id))
        return None

    def action_at(self, now_ns: int) -> FloatArray | None:
        """The action due at `now_ns`, or None (no chunk, chunk exhausted): hold still."""
        due = [c for c in self._pending if c.times_ns[0] <= now_ns + self.tolerance_ns]
        if due:
            self._current = max(due, key=lambda c: c.stamp_ns)
            self._pending = [c for c in self._pending if c.stamp_ns > self._current.stamp_ns]
        cur = self._current
        self.last_executed = None
        if cur is None:
            return None
        idx = np.nonzero(cur.times_ns >= now_ns - self.tolerance_ns)[0]
        if idx.size == 0:
            self._current = None  # exhausted
            return None
        self.stats.executed_points += 1
        self.last_executed = (cur.stamp_ns, cur.frame_id)
        action: FloatArray = cur.actions[int(idx[0])].copy()
        return action

    def has_action_at(self, now_ns: int) -> bool:
        chunks = list(self._pending) + ([self._current] if self._current else [])
        return any(
            c.times_ns[0] <= now_ns + self.tolerance_ns and np.any(c.times_ns >= now_ns - self.tolerance_ns)
            for c in chunks
        )
