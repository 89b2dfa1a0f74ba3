"""Scripted robosuite experts (privileged state): grasp-and-place state machines over OSC_POSE deltas.

Each expert computes a Cartesian target for the end effector (position, orientation, gripper) from the
object poses, then turns it into a delta action: position error / 0.05 m and orientation error
(axis-angle) / 0.5 rad, clipped to a speed limit (the controller's output_max is 0.05 m / 0.5 rad per
step at 20 Hz).  Orientation targets keep the gripper pointing down and rotate it about the vertical to
match the object's yaw (modulo its symmetry).
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from ..arrays import FloatArray
from ..envs.base import Observation, SimEnv
from ..envs.robosuite_env import RobosuiteSim

POS_SCALE, ROT_SCALE = 0.05, 0.5


def _quat_wxyz_to_mat(q: FloatArray) -> FloatArray:
    w, x, y, z = q
    return np.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
        [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
        [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
    ])


def _rot_z(a: float) -> FloatArray:
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def _axis_angle(r: FloatArray) -> FloatArray:
    """Rotation vector of rotation matrix r."""
    cos = max(-1.0, min(1.0, (np.trace(r) - 1.0) / 2.0))
    angle = math.acos(cos)
    if angle < 1e-6:
        return np.zeros(3)
    v = np.array([r[2, 1] - r[1, 2], r[0, 2] - r[2, 0], r[1, 0] - r[0, 1]])
    if angle > math.pi - 1e-3:
        # near pi: use the diagonal
        axis = np.sqrt(np.maximum((np.diag(r) + 1.0) / 2.0, 0.0))
        axis *= np.sign(v + 1e-12)
        scaled: FloatArray = axis / max(np.linalg.norm(axis), 1e-9) * angle
        return scaled
    return v / (2.0 * math.sin(angle)) * angle


def _yaw_of(mat: FloatArray) -> float:
    return math.atan2(mat[1, 0], mat[0, 0])


def _wrap(a: float, period: float) -> float:
    """Wrap to [-period/2, period/2)."""
    return (a + period / 2) % period - period / 2


class _Arm:
    def __init__(self, env: RobosuiteSim, index: int) -> None:
        self.env = env
        robot = env.env.robots[index]
        self.robot = robot
        arm = robot.arms[0]
        self.site_id = robot.eef_site_id[arm]
        self.i_err = np.zeros(3)
        sim = env.env.sim
        try:
            root = robot.robot_model.root_body
            self.base_rot = np.array(sim.data.get_body_xmat(root)).reshape(3, 3)
        except Exception:  # noqa: BLE001 - fall back to world-aligned base
            self.base_rot = np.eye(3)

    def pos(self) -> FloatArray:
        return np.array(self.env.env.sim.data.site_xpos[self.site_id])

    def rot(self) -> FloatArray:
        return np.array(self.env.env.sim.data.site_xmat[self.site_id]).reshape(3, 3)

    def descend(self, target_pos: FloatArray, target_rot: FloatArray, gripper: float, hold_z: float,
                xy_tol: float = 0.004, max_speed: float = 0.3) -> FloatArray:
        """Go down only while centred over the target: stay at min(current, hold_z) while off by > xy_tol."""
        pos = self.pos()
        tgt = np.array(target_pos, dtype=np.float64)
        if np.linalg.norm(tgt[:2] - pos[:2]) > xy_tol:
            tgt[2] = max(min(pos[2], hold_z), tgt[2])
        return self.action(tgt, target_rot, gripper, max_speed=max_speed)

    def rot_err(self, target_rot: FloatArray) -> float:
        return float(np.linalg.norm(_axis_angle(target_rot @ self.rot().T)))

    def action(self, target_pos: FloatArray, target_rot: FloatArray, gripper: float, max_speed: float = 0.6,
               max_rot: float = 0.6) -> FloatArray:
        err = target_pos - self.pos()
        # small integral term: the OSC leaves a few mm of steady-state error (load, posture)
        if np.linalg.norm(err) < 0.02:
            self.i_err = np.clip(self.i_err + 0.3 * err, -0.02, 0.02)
        else:
            self.i_err[:] = 0.0
        dp = (err + self.i_err) / POS_SCALE
        n = np.linalg.norm(dp)
        if n > max_speed:
            dp *= max_speed / n
        dr = _axis_angle(target_rot @ self.rot().T) / ROT_SCALE
        nr = np.linalg.norm(dr)
        if nr > max_rot:
            dr *= max_rot / nr
        # deltas are expressed in the robot base frame
        dp_b = self.base_rot.T @ dp
        dr_b = self.base_rot.T @ dr
        return np.concatenate([dp_b, dr_b, [gripper]])


class _StateMachineExpert:
    name = "robosuite_expert"

    def __init__(self) -> None:
        self.phase = 0
        self.t_phase = 0
        self.memo: dict[str, Any] = {}

    def begin_episode(self, env: SimEnv, seed: int, episode: int) -> None:
        assert isinstance(env, RobosuiteSim)
        self.env = env
        self.arms = [_Arm(env, i) for i in range(env.n_arms)]
        self.phase = 0
        self.t_phase = 0
        self.memo = {}
        self.retries = 0
        self.down_rot = self.arms[0].rot()  # gripper pointing down at reset
        self.setup()

    def end_episode(self) -> dict[str, Any]:
        return {"final_phase": self.phase, "retries": self.retries}

    def setup(self) -> None:
        pass

    def retry(self) -> None:
        """Grasp failed: open and start over from the approach."""
        self.retries = getattr(self, "retries", 0) + 1
        self.phase = 0
        self.t_phase = -1
        self.memo = {}

    def next_phase(self) -> None:
        self.phase += 1
        self.t_phase = -1  # act() increments after step(): the new phase starts at 0

    def body_pos(self, body_id: int) -> FloatArray:
        return np.array(self.env.env.sim.data.body_xpos[body_id])

    def body_rot(self, body_id: int) -> FloatArray:
        return _quat_wxyz_to_mat(np.array(self.env.env.sim.data.body_xquat[body_id]))

    def grasp_rot(self, yaw: float, symmetry: float) -> FloatArray:
        """Gripper-down orientation rotated about world z so that it matches `yaw` modulo `symmetry`."""
        base_yaw = _yaw_of(self.down_rot)
        delta = _wrap(yaw - base_yaw, symmetry)
        return _rot_z(delta) @ self.down_rot

    def act(self, env: SimEnv, obs: Observation | None = None, stamp_ns: int = 0) -> FloatArray | None:
        a = self.step()
        self.t_phase += 1
        return np.clip(a, -1.0, 1.0)

    def step(self) -> FloatArray:
        raise NotImplementedError

    @staticmethod
    def near(a: FloatArray, b: FloatArray, tol: float) -> bool:
        return bool(np.linalg.norm(a - b) < tol)


class LiftExpert(_StateMachineExpert):
    name = "lift_expert"

    def setup(self) -> None:
        self.cube_id = self.env.env.cube_body_id

    def step(self) -> FloatArray:
        arm = self.arms[0]
        cube = self.body_pos(self.cube_id)
        rot = self.grasp_rot(_yaw_of(self.body_rot(self.cube_id)), math.pi / 2)
        if self.phase == 0:  # hover above the cube
            tgt = cube + np.array([0, 0, 0.08])
            ready = self.near(arm.pos(), tgt, 0.015) and arm.rot_err(rot) < 0.08
            if (ready and self.t_phase > 5) or self.t_phase > 60:
                self.next_phase()
            return arm.action(tgt, rot, -1.0)
        if self.phase == 1:  # descend
            tgt = cube + np.array([0, 0, -0.003])
            if self.near(arm.pos(), tgt, 0.008) or self.t_phase > 40:
                self.next_phase()
            return arm.action(tgt, rot, -1.0, max_speed=0.4)
        if self.phase == 2:  # close
            if self.t_phase == 0:
                self.memo["grasp"] = arm.pos()
            if self.t_phase > 8:
                self.next_phase()
            return arm.action(self.memo["grasp"], rot, 1.0)
        tgt = self.memo["grasp"] + np.array([0, 0, 0.2])  # lift
        return arm.action(tgt, rot, 1.0, max_speed=0.5)


class CanExpert(_StateMachineExpert):
    name = "can_expert"

    def setup(self) -> None:
        e = self.env.env
        obj = [o for o in e.objects if o.name.lower().startswith("can")][0]
        self.obj_id = e.obj_body_id[obj.name]
        self.target = np.array(e.target_bin_placements[e.object_to_id["can"]])

    def step(self) -> FloatArray:
        arm = self.arms[0]
        can = self.body_pos(self.obj_id)
        rot = self.down_rot
        safe_z = self.target[2] + 0.2
        if self.phase == 0:  # hover
            tgt = can + np.array([0, 0, 0.1])
            if (self.near(arm.pos(), tgt, 0.015) and self.t_phase > 5) or self.t_phase > 80:
                self.next_phase()
            return arm.action(tgt, rot, -1.0, max_speed=1.0)
        if self.phase == 1:  # descend around the can
            tgt = can + np.array([0, 0, 0.005])
            if self.near(arm.pos(), tgt, 0.01) or self.t_phase > 50:
                self.next_phase()
            return arm.action(tgt, rot, -1.0, max_speed=0.4)
        if self.phase == 2:  # close
            if self.t_phase == 0:
                self.memo["grasp"] = arm.pos()
                self.memo["obj_z"] = can[2]
            if self.t_phase > 10:
                self.next_phase()
            return arm.action(self.memo["grasp"], rot, 1.0)
        if self.phase == 3:  # lift
            tgt = np.array([*self.memo["grasp"][:2], safe_z])
            if arm.pos()[2] > self.memo["grasp"][2] + 0.06 and can[2] < self.memo["obj_z"] + 0.02:
                self.retry()  # the can stayed on the table
            elif arm.pos()[2] > safe_z - 0.03 or self.t_phase > 60:
                self.next_phase()
            return arm.action(tgt, rot, 1.0)
        if self.phase == 4:  # carry over the bin (object xy onto target xy)
            offset = can[:2] - arm.pos()[:2]
            tgt = np.array([*(self.target[:2] - offset), safe_z])
            if self.near(can[:2], self.target[:2], 0.02) or self.t_phase > 100:
                self.next_phase()
            return arm.action(tgt, rot, 1.0, max_speed=1.0)
        if self.phase == 5:  # lower
            tgt = np.array([*arm.pos()[:2], self.target[2] + 0.12])
            if arm.pos()[2] < self.target[2] + 0.14 or self.t_phase > 40:
                self.next_phase()
            return arm.action(tgt, rot, 1.0, max_speed=0.4)
        if self.phase == 6:  # release
            if self.t_phase == 0:
                self.memo["release"] = arm.pos()
            if self.t_phase > 8:
                self.next_phase()
            return arm.action(self.memo["release"], rot, -1.0)
        tgt = self.memo["release"] + np.array([0, 0, 0.15])  # retreat
        return arm.action(tgt, rot, -1.0)


class SquareExpert(_StateMachineExpert):
    name = "square_expert"

    def setup(self) -> None:
        e = self.env.env
        nut = e.nuts[0]
        self.nut_id = e.obj_body_id[nut.name]
        self.handle_site = e.sim.model.site_name2id(nut.important_sites["handle"])
        self.peg_id = e.peg1_body_id
        self.table_z = float(e.table_offset[2])

    def handle(self) -> FloatArray:
        return np.array(self.env.env.sim.data.site_xpos[self.handle_site])

    def step(self) -> FloatArray:
        arm = self.arms[0]
        nut = self.body_pos(self.nut_id)
        nut_rot = self.body_rot(self.nut_id)
        handle = self.handle()
        peg = self.body_pos(self.peg_id)
        # handle axis = nut x axis; the fingers (closing along the gripper x axis) must close across it.
        # Plan once: which of the two finger orientations to grasp with and which of the three allowed final
        # handle directions (sideways or towards the robot: reachable) to turn the nut to, keeping the wrist
        # rotation from its reset yaw small.
        handle_yaw = _yaw_of(nut_rot)
        if "grasp_delta" not in self.memo:
            base = _yaw_of(self.down_rot)
            best = None
            for g in (handle_yaw + math.pi / 2, handle_yaw - math.pi / 2):
                dg = _wrap(g - base, 2 * math.pi)
                for target in (math.pi / 2, math.pi, -math.pi / 2):
                    df = dg + _wrap(target - handle_yaw, 2 * math.pi)
                    # turning the gripper far clockwise (negative yaw) from its reset yaw stalls the arm
                    # (wrist joint limit): penalise it
                    cost = max(abs(dg), abs(df)) + 0.1 * abs(df - dg) + (1.0 if dg < -0.8 else 0.0)
                    if best is None or cost < best[0]:
                        best = (cost, dg, target)
            assert best is not None
            self.memo["grasp_delta"], self.memo["handle_target"] = best[1], best[2]
            self.memo["plan_yaw"] = handle_yaw
        # follow the handle yaw while approaching (closed loop, in case the nut gets nudged)
        yaw_drift = _wrap(handle_yaw - self.memo["plan_yaw"], 2 * math.pi)
        grip_rot = _rot_z(self.memo["grasp_delta"] + yaw_drift) @ self.down_rot
        if self.phase == 0:  # hover above the handle
            tgt = handle + np.array([0, 0, 0.08])
            ready = self.near(arm.pos(), tgt, 0.008) and arm.rot_err(grip_rot) < 0.05
            if (ready and self.t_phase > 5) or self.t_phase > 80:
                self.next_phase()
                self.memo["hover_z"] = tgt[2]
            return arm.action(tgt, grip_rot, -1.0, max_speed=1.0)
        if self.phase == 1:  # descend
            tgt = np.array([handle[0], handle[1], max(handle[2] + 0.004, self.table_z + 0.014)])
            if self.near(arm.pos(), tgt, 0.008) or self.t_phase > 60:
                self.next_phase()
            return arm.descend(tgt, grip_rot, -1.0, hold_z=self.memo["hover_z"], xy_tol=0.007, max_speed=0.25)
        if self.phase == 2:  # close
            if self.t_phase == 0:
                self.memo["grasp"] = arm.pos()
                self.memo["rot"] = arm.rot()
                self.memo["obj_z"] = nut[2]
            if self.t_phase > 10:
                self.next_phase()
            return arm.action(self.memo["grasp"], self.memo["rot"], 1.0)
        # Align the nut's yaw with the peg (square: 90 degree symmetry) by rotating about z.  Of the four
        # equivalent yaws, keep the handle pointing sideways or towards the robot, never away from it: the
        # gripper then stays within the arm's reach when the nut's centre is over the peg.
        # closed loop on the nut's yaw (it can turn in the fingers): gripper yaw += nut yaw error
        yaw_err = _wrap(self.memo["handle_target"] - handle_yaw, 2 * math.pi)
        grip_yaw = _yaw_of(arm.rot()) + yaw_err
        carry_rot = _rot_z(_wrap(grip_yaw - _yaw_of(self.down_rot), 2 * math.pi)) @ self.down_rot
        safe_z = self.table_z + 0.2
        if self.phase == 3:  # lift and rotate
            tgt = np.array([*self.memo["grasp"][:2], safe_z])
            if arm.pos()[2] > self.memo["grasp"][2] + 0.06 and nut[2] < self.memo["obj_z"] + 0.02:
                self.retry()  # the nut stayed on the table
                return arm.action(arm.pos() + np.array([0, 0, 0.02]), arm.rot(), -1.0)
            if (arm.pos()[2] > safe_z - 0.03 and abs(yaw_err) < 0.03) or self.t_phase > 80:
                self.next_phase()
            return arm.action(tgt, carry_rot, 1.0)
        offset = nut[:2] - arm.pos()[:2]
        if self.phase == 4:  # carry the nut centre over the peg
            tgt = np.array([*(peg[:2] - offset), safe_z])
            if self.near(nut[:2], peg[:2], 0.008) or self.t_phase > 120:
                self.next_phase()
            return arm.action(tgt, carry_rot, 1.0, max_speed=1.0 if self.t_phase < 40 else 0.5)
        if self.phase == 5:  # lower onto the peg, keep centring
            tgt = np.array([*(peg[:2] - offset), arm.pos()[2] - 0.03])
            if nut[2] < self.table_z + 0.04 or self.t_phase > 60:
                self.next_phase()
            return arm.action(tgt, carry_rot, 1.0, max_speed=0.3)
        if self.phase == 6:  # release
            if self.t_phase == 0:
                self.memo["release"] = arm.pos()
            if self.t_phase > 8:
                self.next_phase()
            return arm.action(self.memo["release"], carry_rot, -1.0)
        tgt = self.memo["release"] + np.array([0, 0, 0.15])
        return arm.action(tgt, carry_rot, -1.0)


def make_robosuite_expert(task: str) -> Any:
    from .tool_hang_expert import ToolHangExpert
    from .transport_expert import TransportExpert

    experts: dict[str, type] = {"lift": LiftExpert, "can": CanExpert, "square": SquareExpert,
                                "tool_hang": ToolHangExpert, "transport": TransportExpert}
    if task not in experts:
        raise NotImplementedError(f"no scripted expert for {task!r} yet (have: {sorted(experts)})")
    return experts[task]()
