"""Scripted PushT expert: pushing primitives planned with a replica of the simulator.

PushT is quasi-static (space damping 0: the block only moves while it is pushed) and deterministic, so a
candidate push can be checked by simulating it on a replica of the scene.  Each decision:

1. candidate contacts are sampled along the T's outline (outward normal n at each);
2. for each, the agent is placed just outside the contact (pre-push point a = c + n * (r + gap)) and a
   straight push along -n is simulated on the replica; the block pose is scored after every control step
   (mean distance of the T's 8 outline vertices to the goal pose), so one rollout scores every push length;
3. the best (score + time penalty for travel and push) wins; the agent travels to `a` around the block
   (shortest path over an inflated convex hull of the T), dwells briefly, pushes, and the planner
   re-plans from the real state.

Close to the goal the push step shrinks and coverage (the success criterion) is evaluated directly.
"""

from __future__ import annotations

import heapq
import math
from dataclasses import dataclass
from typing import Any

import numpy as np
import pymunk
import shapely.geometry as sg
from shapely.prepared import prep

from ..arrays import FloatArray
from ..envs.base import Observation, SimEnv
from ..envs.pusht import GOAL_POSE, PushTSim

AGENT_R = 15.0
KP, KV, DT, SUBSTEPS = 100.0, 20.0, 0.01, 10
# T outline in the block frame (counter-clockwise in y-down screen coordinates is irrelevant here).
T_OUTLINE = np.array(
    [[-60, 0], [60, 0], [60, 30], [15, 30], [15, 120], [-15, 120], [-15, 30], [-60, 30]], dtype=np.float64
)
T_BAR = np.array([[-60, 30], [60, 30], [60, 0], [-60, 0]], dtype=np.float64)
T_STEM = np.array([[-15, 30], [-15, 120], [15, 120], [15, 30]], dtype=np.float64)
T_AREA = 120 * 30 + 30 * 90
LO, HI = 24.0, 488.0  # reachable agent centre range (walls at 5 / 506, radius 2, agent radius 15)


def transform(points: FloatArray, pose: FloatArray) -> FloatArray:
    c, s = math.cos(pose[2]), math.sin(pose[2])
    moved: FloatArray = points @ np.array([[c, s], [-s, c]]) + pose[:2]
    return moved


GOAL_VERTS = transform(T_OUTLINE, GOAL_POSE)
_GOAL_GEOM = sg.Polygon(T_BAR @ np.eye(2)).union(sg.Polygon(T_STEM))


def pose_cost(pose: FloatArray) -> float:
    return float(np.mean(np.linalg.norm(transform(T_OUTLINE, pose) - GOAL_VERTS, axis=1)))


def _t_geom(pose: FloatArray) -> Any:
    return sg.MultiPolygon([sg.Polygon(transform(T_BAR, pose)), sg.Polygon(transform(T_STEM, pose))])


_GOAL_T = _t_geom(GOAL_POSE)


def coverage(pose: FloatArray) -> float:
    return float(_GOAL_T.intersection(_t_geom(pose)).area / _GOAL_T.area)


def _outline_contacts(spacing: float) -> list[tuple[FloatArray, FloatArray]]:
    """(point, outward normal) samples along the T outline, in the block frame."""
    out = []
    n = len(T_OUTLINE)
    # orientation: signed area decides on which side the outside is
    area2 = sum(T_OUTLINE[i, 0] * T_OUTLINE[(i + 1) % n, 1] - T_OUTLINE[(i + 1) % n, 0] * T_OUTLINE[i, 1]
                for i in range(n))
    for i in range(n):
        p0, p1 = T_OUTLINE[i], T_OUTLINE[(i + 1) % n]
        e = p1 - p0
        length = float(np.linalg.norm(e))
        t = e / length
        normal = np.array([t[1], -t[0]]) if area2 > 0 else np.array([-t[1], t[0]])
        k = max(1, int(round(length / spacing)))
        for j in range(k):
            out.append((p0 + e * (j + 0.5) / k, normal))
    return out


CONTACTS_COARSE = _outline_contacts(10.0)


class PushTReplica:
    """A copy of gym-pusht's scene (walls, kinematic agent, tee) that can be set to any state."""

    def __init__(self) -> None:
        from gym_pusht.envs.pusht import PushTEnv

        self.space = pymunk.Space()
        self.space.gravity = 0, 0
        self.space.damping = 0.0
        walls = [((5, 506), (5, 5)), ((5, 5), (506, 5)), ((506, 5), (506, 506)), ((5, 506), (506, 506))]
        self.space.add(*[pymunk.Segment(self.space.static_body, a, b, 2) for a, b in walls])
        self.agent = PushTEnv.add_circle(self.space, (256, 400), 15)
        self.block, _ = PushTEnv.add_tee(self.space, (256, 300), 0)

    def set_state(self, agent_pos: FloatArray, agent_vel: FloatArray, block_pose: FloatArray) -> None:
        self.agent.position = (float(agent_pos[0]), float(agent_pos[1]))
        self.agent.velocity = (float(agent_vel[0]), float(agent_vel[1]))
        # angle first: pymunk rotates about the centre of gravity, which would move `position`
        self.block.angle = float(block_pose[2])
        self.block.position = (float(block_pose[0]), float(block_pose[1]))
        self.block.velocity = (0.0, 0.0)
        self.block.angular_velocity = 0.0
        self.space.reindex_shapes_for_body(self.block)
        self.space.reindex_shapes_for_body(self.agent)

    def step(self, target: FloatArray) -> None:
        tx, ty = float(target[0]), float(target[1])
        agent = self.agent
        for _ in range(SUBSTEPS):
            px, py = agent.position
            vx, vy = agent.velocity
            agent.velocity = (vx + (KP * (tx - px) - KV * vx) * DT, vy + (KP * (ty - py) - KV * vy) * DT)
            self.space.step(DT)

    def block_pose(self) -> FloatArray:
        b = self.block
        return np.array([b.position.x, b.position.y, b.angle])


@dataclass
class _Plan:
    score: float
    approach: FloatArray  # pre-push point (world)
    direction: FloatArray  # unit push direction (world)
    n_push: int
    step_len: float
    expected_cost: float


class _Hull:
    """Inflated convex hull of the T for routing the agent around the block."""

    def __init__(self, pose: FloatArray, obstacle_margin: float, route_margin: float) -> None:
        verts = transform(T_OUTLINE, pose)
        hull = sg.MultiPoint([tuple(v) for v in verts]).convex_hull
        self.obstacle = prep(hull.buffer(obstacle_margin, quad_segs=2))
        ring = hull.buffer(route_margin, quad_segs=2).exterior
        pts = np.array(ring.coords)[:-1]
        self.nodes = np.clip(pts, LO, HI)

    def outside(self, p: FloatArray) -> bool:
        return not self.obstacle.intersects(sg.Point(float(p[0]), float(p[1])))

    def free(self, a: FloatArray, b: FloatArray) -> bool:
        return not self.obstacle.intersects(sg.LineString([tuple(a), tuple(b)]))

    def route(self, start: FloatArray, goal: FloatArray) -> list[FloatArray]:
        if self.free(start, goal):
            return [goal]
        nodes = [start, goal] + list(self.nodes)
        n = len(nodes)
        dist = [math.inf] * n
        prev = [-1] * n
        dist[0] = 0.0
        heap = [(0.0, 0)]
        k = len(self.nodes)
        while heap:
            d, i = heapq.heappop(heap)
            if d > dist[i]:
                continue
            if i == 1:
                break
            if i == 0:
                cands = list(range(1, n))
            elif i >= 2:
                j = i - 2
                cands = [1, 2 + (j + 1) % k, 2 + (j - 1) % k]
            else:
                cands = []
            for c in cands:
                if c == 0:
                    continue
                direct_ring = i >= 2 and c >= 2
                if not direct_ring and not self.free(nodes[i], nodes[c]):
                    continue
                nd = d + float(np.linalg.norm(nodes[i] - nodes[c]))
                if nd < dist[c]:
                    dist[c], prev[c] = nd, i
                    heapq.heappush(heap, (nd, c))
        if dist[1] == math.inf:
            return [goal]
        path = []
        i = 1
        while i != 0:
            path.append(nodes[i])
            i = prev[i]
        return path[::-1]


class PushTExpert:
    """Closed-loop planner; `act` returns agent targets in [0, 512]^2."""

    name = "pusht_planner"

    def __init__(
        self,
        travel_speed: float = 25.0,
        push_step: float = 8.0,
        fine_push_step: float = 2.0,
        gap: float = 4.0,
        max_push: float = 160.0,
        time_penalty: float = 0.15,
        dwell_steps: int = 2,
        n_verify: int = 6,
    ) -> None:
        self.travel_speed = travel_speed
        self.push_step = push_step
        self.fine_push_step = fine_push_step
        self.gap = gap
        self.max_push = max_push
        self.time_penalty = time_penalty
        self.dwell_steps = dwell_steps
        self.n_verify = n_verify
        self.replica = PushTReplica()
        self.queue: list[FloatArray] = []
        self.last_dir: FloatArray | None = None
        self.n_plans = 0

    def begin_episode(self, env: SimEnv, seed: int, episode: int) -> None:
        self.queue = []
        self.last_dir = None
        self.n_plans = 0

    def end_episode(self) -> dict[str, Any]:
        return {"plans": self.n_plans}

    def act(self, env: SimEnv, obs: Observation | None = None, stamp_ns: int = 0) -> FloatArray | None:
        assert isinstance(env, PushTSim)
        if not self.queue:
            self._plan(env)
        if not self.queue:
            return None
        return np.clip(self.queue.pop(0), 0.0, 512.0)

    # -- planning --
    def _simulate(self, agent0: FloatArray, block: FloatArray, direction: FloatArray, step_len: float,
                  n_steps: int, fine: bool) -> tuple[int, float, float]:
        """Best prefix (steps, cost, coverage) of a straight push from agent0 along direction."""
        r = self.replica
        r.set_state(agent0, np.zeros(2), block)
        best = (0, pose_cost(block), -1.0)
        target = agent0.copy()
        for k in range(1, n_steps + 1):
            target = target + direction * step_len
            if not (LO <= target[0] <= HI and LO <= target[1] <= HI):
                break
            r.step(target)
            pose = r.block_pose()
            c = pose_cost(pose)
            cov = coverage(pose) if c < 12.0 else -1.0
            if cov > 0.955:
                return k, c - 1000.0, cov  # success: take it
            if c < best[1]:
                best = (k, c, cov)
        return best

    def _plan(self, env: PushTSim) -> None:
        self.n_plans += 1
        agent = env.agent_pos()
        block = env.block_pose()
        c0 = pose_cost(block)
        fine = c0 < 25.0
        if c0 < 10.0:
            step_len = self.fine_push_step
        elif fine:
            step_len = 0.5 * (self.fine_push_step + self.push_step)
        else:
            step_len = self.push_step
        max_push = min(self.max_push, 10.0 + 2.0 * c0) if fine else self.max_push
        n_steps = max(2, int(max_push / step_len))
        hull = _Hull(block, obstacle_margin=AGENT_R + 1.0, route_margin=AGENT_R + 10.0)
        block_geom = prep(_t_geom(block).buffer(AGENT_R + 1.0, quad_segs=4))
        cands: list[_Plan] = []
        for local_p, local_n in CONTACTS_COARSE:
            c, s = math.cos(block[2]), math.sin(block[2])
            rot = np.array([[c, -s], [s, c]])
            p = rot @ local_p + block[:2]
            nrm = rot @ local_n
            approach = p + nrm * (AGENT_R + self.gap)
            if not (LO <= approach[0] <= HI and LO <= approach[1] <= HI):
                continue
            if block_geom.contains(sg.Point(tuple(approach))):
                continue  # inside a concave corner: the agent would overlap the block
            direction = -nrm
            k, cost, _ = self._simulate(approach, block, direction, step_len, n_steps, fine)
            if k == 0:
                continue
            travel = float(np.linalg.norm(approach - agent)) / self.travel_speed
            score = cost + self.time_penalty * (travel + k + self.dwell_steps)
            cands.append(_Plan(score, approach, direction, k, step_len, cost))
        cands.sort(key=lambda p: p.score)
        # re-rank the best few by simulating the full target sequence from the true state
        agent_vel = np.array(env.gym_env.agent.velocity, dtype=np.float64)
        best_q: list[FloatArray] | None = None
        best_score = math.inf
        best_cost = math.inf
        for plan in cands[: self.n_verify]:
            targets = self._targets(agent, plan, hull)
            r = self.replica
            r.set_state(agent, agent_vel, block)
            final = len(targets)
            cost = c0
            for i, t in enumerate(targets):
                r.step(np.clip(t, 0.0, 512.0))
                pose = r.block_pose()
                cost = pose_cost(pose)
                if cost < 12.0 and coverage(pose) > 0.955:
                    final = i + 1
                    cost -= 1000.0
                    break
            score = cost + self.time_penalty * final
            if score < best_score:
                best_score, best_cost, best_q = score, cost, targets[:final]
                best_plan = plan
        if best_q is None or best_cost >= c0 - 0.05:
            # no improving push: wiggle so that the next plan starts from elsewhere
            rng = np.random.default_rng(self.n_plans)
            self.queue = [np.clip(agent + rng.normal(0, 30, 2), LO, HI)]
            self.last_dir = None
            return
        self.queue = best_q
        self.last_dir = best_plan.direction

    def _targets(self, agent: FloatArray, plan: _Plan, hull: _Hull) -> list[FloatArray]:
        targets: list[FloatArray] = []
        start = agent
        if self.last_dir is not None:
            back = np.clip(agent - self.last_dir * 10.0, LO, HI)
            targets.append(back)
            start = back
        # Contacts in the T's concave corners lie inside the hull: enter them along the contact normal
        # from a point outside the hull.
        normal = -plan.direction
        pre = plan.approach.copy()
        for _ in range(30):
            if hull.outside(pre):
                break
            pre = pre + normal * 5.0
        waypoints = hull.route(start, pre)
        if not np.allclose(pre, plan.approach):
            waypoints.append(plan.approach)
        pos = start
        for w in waypoints:
            seg = w - pos
            dist = float(np.linalg.norm(seg))
            n = max(1, int(math.ceil(dist / self.travel_speed)))
            for i in range(1, n + 1):
                targets.append(pos + seg * i / n)
            pos = w
        targets += [plan.approach.copy() for _ in range(self.dwell_steps)]
        tgt = plan.approach.copy()
        for _ in range(plan.n_push):
            tgt = tgt + plan.direction * plan.step_len
            targets.append(tgt.copy())
        return targets

