"""Scripted expert for robosuite TwoArmTransport (two opposed Pandas, privileged state).

robosuite counts the task done when the payload (a hammer) touches the target bin's base and the trash cube
touches the trash bin's base.  The start bin (lid on, hammer inside) is on robot 0's table, the target bin
(trash inside) and the trash bin on robot 1's table; neither arm reaches the other table, so the hammer is
handed over above the gap between the tables.

robot 0: lid handle -> lift the lid off and put it down beside the bin -> grasp the hammer handle near the
         head -> carry it to the hand-over pose (handle along the y axis, head towards robot 0) -> hold until
         robot 1 has closed on the other end of the handle -> open and back away.
robot 1: trash cube -> drop it into the trash bin -> wait above the hand-over point -> grasp the handle's
         free end -> once robot 0 has let go, lift, carry the hammer over the target bin, lower and release.

Both arms run their own phase machine each step; they meet only at the hand-over.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from ..arrays import FloatArray
from .robosuite_experts import _Arm, _StateMachineExpert, _wrap

DOWN = np.array([0.0, 0.0, -1.0])
HANDOVER = np.array([0.0, -0.005, 1.08])  # hammer handle centre at the hand-over
SAFE_Z = 1.08
# along the handle from its centre: robot 0 towards the head (not closer: a finger touching the head drags the
# hammer up when robot 0 lets go), robot 1 away from it
GRASP_OFFSET = (0.035, 0.075)


def grip_rot(approach: FloatArray, closing: FloatArray, ref: FloatArray, flip: bool = True) -> FloatArray:
    """End-effector orientation with its z axis along `approach` and the fingers closing along `closing`
    (the site's x axis), the sign of `closing` picked to stay nearest to the orientation `ref` (with `flip`)."""
    z = approach / np.linalg.norm(approach)
    x = closing - np.dot(closing, z) * z
    x /= np.linalg.norm(x)
    if flip and np.dot(x, ref[:, 0]) < 0:
        x = -x
    return np.column_stack([x, np.cross(z, x), z])


class _Phases:
    """Phase counter of one arm."""

    def __init__(self, names: list[str]) -> None:
        self.names = names
        self.i = 0
        self.t = 0

    @property
    def name(self) -> str:
        return self.names[self.i]

    def go(self, name: str) -> None:
        self.i = self.names.index(name)
        self.t = -1  # incremented after this step

    def next(self) -> None:
        self.go(self.names[self.i + 1])


ARM0 = ["lid_hover", "lid_descend", "lid_close", "lid_lift", "lid_move", "lid_lower", "lid_release", "lid_up",
        "pay_hover", "pay_descend", "pay_close", "pay_lift", "pay_carry", "pay_wait", "pay_release", "pay_retreat",
        "done"]
ARM1 = ["tr_hover", "tr_descend", "tr_close", "tr_lift", "tr_carry", "tr_release", "ho_wait", "ho_hover",
        "ho_descend", "ho_close", "ho_hold", "ho_lift", "ho_carry", "ho_lower", "ho_release", "ho_retreat"]


class TransportExpert(_StateMachineExpert):
    name = "transport_expert"

    def setup(self) -> None:
        e = self.env.env
        if self.env.n_arms != 2:
            raise ValueError(f"TransportExpert needs the two-arm TwoArmTransport env, got {self.env.n_arms} arm(s)")
        self.tr = e.transport
        m = e.sim.model
        self.handle_geom = m.geom_name2id("payload_handle")
        self.head_geom = m.geom_name2id("payload_head")
        self.table_z = float(e.table_offsets[0][2])
        self.bin_top = self.table_z + float(self.tr.bin_size[2])  # top of the bin walls
        self.ph = [_Phases(ARM0), _Phases(ARM1)]
        self.down = [a.rot() for a in self.arms]
        self.m0: dict[str, Any] = {}
        self.m1: dict[str, Any] = {}
        self.retries = 0

    def end_episode(self) -> dict[str, Any]:
        return {"final_phase": [p.name for p in self.ph], "retries": self.retries}

    # hammer geometry -------------------------------------------------------------------------------------------
    def handle_center(self) -> FloatArray:
        return np.array(self.env.env.sim.data.geom_xpos[self.handle_geom])

    def handle_axis(self) -> FloatArray:
        """Unit vector along the handle, from its centre towards the head."""
        d = self.env.env.sim.data
        axis = np.array(d.geom_xmat[self.handle_geom]).reshape(3, 3)[:, 2]
        if np.dot(axis, np.array(d.geom_xpos[self.head_geom]) - self.handle_center()) < 0:
            axis = -axis
        return axis

    def across_handle(self, arm: _Arm, ref: FloatArray) -> FloatArray:
        u = self.handle_axis()
        return grip_rot(DOWN, np.cross(np.array([0.0, 0.0, 1.0]), u), ref)

    def wrist_angle(self, index: int) -> float:
        """The arm's last joint (the wrist's rotation about the gripper axis)."""
        robot = self.arms[index].robot
        return float(self.env.env.sim.data.qpos[robot._ref_joint_pos_indexes[-1]])

    def plan_payload_grasp(self) -> float:
        """Robot 0 turns the hammer after grasping it (head towards -y).  Of the two finger orientations across
        the handle, pick the one that keeps the wrist joint inside its range both at the grasp and after that
        turn; returns the sign of the closing axis (the site's x axis) relative to z x (handle axis)."""
        arm = self.arms[0]
        u = self.handle_axis()
        handle_yaw = math.atan2(u[1], u[0])
        turn = _wrap(-math.pi / 2 - handle_yaw, 2 * math.pi)
        x_now = arm.rot()[:, 0]
        yaw_now = math.atan2(x_now[1], x_now[0])
        q_now = self.wrist_angle(0)
        best: tuple[float, float] | None = None
        for sign in (1.0, -1.0):
            x = sign * np.cross(np.array([0.0, 0.0, 1.0]), u)
            dg = _wrap(math.atan2(x[1], x[0]) - yaw_now, 2 * math.pi)
            # gripper pointing down: the wrist joint turns opposite to the world yaw
            q_grasp = q_now - dg
            q_final = q_grasp - turn
            cost = max(abs(q_grasp), abs(q_final))
            if best is None or cost < best[0]:
                best = (cost, sign)
        assert best is not None
        return best[1]

    # -------------------------------------------------------------------------------------------------------------
    def step(self) -> FloatArray:
        a0 = self.arm0()
        a1 = self.arm1()
        for p in self.ph:
            p.t += 1
        return np.concatenate([a0, a1])

    def act(self, env: Any, obs: Any = None, stamp_ns: int = 0) -> FloatArray | None:
        return np.clip(self.step(), -1.0, 1.0)

    def arm0(self) -> FloatArray:
        arm, p, mem = self.arms[0], self.ph[0], self.m0
        lid = np.array(self.tr.lid_handle_pos)
        lid_rot = grip_rot(DOWN, np.array([1.0, 0.0, 0.0]), self.down[0])  # the handle is long along y
        n = p.name
        if n == "lid_hover":
            tgt = lid + np.array([0, 0, 0.08])
            if (self.near(arm.pos(), tgt, 0.012) and arm.rot_err(lid_rot) < 0.06) or p.t > 80:
                p.next()
            return arm.action(tgt, lid_rot, -1.0, max_speed=1.0)
        if n == "lid_descend":
            tgt = lid + np.array([0, 0, 0.002])
            if self.near(arm.pos(), tgt, 0.006) or p.t > 40:
                p.next()
            return arm.descend(tgt, lid_rot, -1.0, hold_z=lid[2] + 0.08, xy_tol=0.006, max_speed=0.4)
        if n == "lid_close":
            if p.t == 0:
                mem["grasp"] = arm.pos()
            if p.t > 10:
                p.next()
            return arm.action(mem["grasp"], lid_rot, 1.0)
        if n == "lid_lift":
            tgt = np.array([*mem["grasp"][:2], mem["grasp"][2] + 0.12])
            if arm.pos()[2] > mem["grasp"][2] + 0.06 and lid[2] < mem["grasp"][2] + 0.02:
                self.retries += 1
                p.go("lid_hover")  # the lid stayed on the bin
            elif arm.pos()[2] > tgt[2] - 0.02 or p.t > 50:
                p.next()
            return arm.action(tgt, lid_rot, 1.0)
        if n == "lid_move":  # to the free half of the table (x < 0)
            tgt = np.array([-0.2, mem["grasp"][1], mem["grasp"][2] + 0.12])
            if self.near(arm.pos()[:2], tgt[:2], 0.03) or p.t > 80:
                p.next()
            return arm.action(tgt, lid_rot, 1.0, max_speed=1.0)
        if n == "lid_lower":
            tgt = np.array([-0.2, mem["grasp"][1], self.table_z + 0.05])
            if arm.pos()[2] < tgt[2] + 0.015 or p.t > 50:
                p.next()
            return arm.action(tgt, lid_rot, 1.0, max_speed=0.6)
        if n == "lid_release":
            if p.t == 0:
                mem["release"] = arm.pos()
            if p.t > 8:
                p.next()
            return arm.action(mem["release"], lid_rot, -1.0)
        if n == "lid_up":
            tgt = mem["release"] + np.array([0, 0, 0.15])
            if arm.pos()[2] > tgt[2] - 0.05 or p.t > 30:
                p.next()
            return arm.action(tgt, lid_rot, -1.0, max_speed=1.0)
        # hammer ----------------------------------------------------------------------------------------------
        c, u = self.handle_center(), self.handle_axis()
        if n in ("pay_hover", "pay_descend"):
            if "grasp_sign" not in mem:
                mem["grasp_sign"] = self.plan_payload_grasp()
            rot = grip_rot(DOWN, mem["grasp_sign"] * np.cross(np.array([0.0, 0.0, 1.0]), u), np.eye(3), flip=False)
            g = c + GRASP_OFFSET[0] * u
            hover_z = max(g[2] + 0.1, self.bin_top + 0.06)  # above the bin walls
            if n == "pay_hover":
                tgt = np.array([g[0], g[1], hover_z])
                if (self.near(arm.pos(), tgt, 0.012) and arm.rot_err(rot) < 0.06 and p.t > 5) or p.t > 100:
                    p.next()
                return arm.action(tgt, rot, -1.0, max_speed=1.0)
            tgt = g + np.array([0, 0, 0.004])
            if self.near(arm.pos(), tgt, 0.006) or p.t > 50:
                p.next()
            return arm.descend(tgt, rot, -1.0, hold_z=hover_z, xy_tol=0.006, max_speed=0.5)
        if n == "pay_close":
            if p.t == 0:
                mem["grasp"] = arm.pos()
                mem["rot"] = arm.rot()
                mem["obj_z"] = c[2]
            if p.t > 10:
                p.next()
            return arm.action(mem["grasp"], mem["rot"], 1.0)
        # carrying: turn the gripper so that the handle points along -y (head towards robot 0), closed loop on
        # the handle's yaw; the grasp point's offset along the handle is measured, not assumed
        yaw_err = _wrap(-math.pi / 2 - math.atan2(u[1], u[0]), 2 * math.pi)
        carry_rot = _rot_about_z(yaw_err) @ arm.rot()
        carry_rot = grip_rot(DOWN, carry_rot[:, 0], carry_rot)
        if n == "pay_lift":
            tgt = np.array([*mem["grasp"][:2], SAFE_Z + 0.05])
            if arm.pos()[2] > mem["grasp"][2] + 0.06 and c[2] < mem["obj_z"] + 0.02:
                self.retries += 1
                mem.pop("grasp_sign", None)
                p.go("pay_hover")
                return arm.action(arm.pos() + np.array([0, 0, 0.02]), arm.rot(), -1.0)
            if arm.pos()[2] > tgt[2] - 0.03 or p.t > 60:
                # where the gripper must be for the handle centre to be at HANDOVER with the handle along -y
                off = arm.pos() - c
                along = float(np.dot(off, u))
                mem["handover"] = HANDOVER + np.array([0.0, -along, off[2]])
                p.next()
            return arm.action(tgt, carry_rot, 1.0)
        if n == "pay_carry":
            if (self.near(arm.pos(), mem["handover"], 0.01) and abs(yaw_err) < 0.04) or p.t > 150:
                mem["wait_rot"] = carry_rot
                p.next()
            return arm.action(mem["handover"], carry_rot, 1.0, max_speed=1.0 if p.t < 40 else 0.4)
        if n == "pay_wait":  # hold still (a fixed target: following the swinging hammer would rock it more)
            if self.m1.get("closed"):
                p.next()
            return arm.action(mem["handover"], mem["wait_rot"], 1.0, max_speed=0.3)
        if n == "pay_release":
            if p.t == 0:
                mem["release"] = arm.pos()
                mem["rot"] = arm.rot()
            if p.t > 10:
                mem["released"] = True
                p.next()
            return arm.action(mem["release"], mem["rot"], -1.0)
        if n == "pay_retreat":  # straight up first: backing away at once would sweep the fingers into the head
            tgt = mem["release"] + np.array([0, 0, 0.1])
            if arm.pos()[2] > tgt[2] - 0.02 or p.t > 40:
                mem["clear"] = True
                p.next()
            return arm.action(tgt, mem["rot"], -1.0, max_speed=0.5)
        tgt = mem["release"] + np.array([0, -0.25, 0.1])  # back away towards robot 0
        return arm.action(tgt, mem["rot"], -1.0, max_speed=0.8)

    def arm1(self) -> FloatArray:
        arm, p, mem = self.arms[1], self.ph[1], self.m1
        n = p.name
        bin_z = self.table_z
        if n.startswith("tr_"):
            trash = np.array(self.tr.trash_pos)
            trash_mat = np.array(self.env.env.sim.data.body_xmat[self.tr.trash_body_id]).reshape(3, 3)
            rot = grip_rot(DOWN, _cube_axis(trash_mat, self.down[1][:, 0]), self.down[1])
            if n == "tr_hover":
                tgt = np.array([trash[0], trash[1], max(trash[2] + 0.1, self.bin_top + 0.06)])
                if (self.near(arm.pos(), tgt, 0.012) and arm.rot_err(rot) < 0.06 and p.t > 5) or p.t > 80:
                    p.next()
                return arm.action(tgt, rot, -1.0, max_speed=1.0)
            if n == "tr_descend":
                tgt = trash + np.array([0, 0, -0.002])
                if self.near(arm.pos(), tgt, 0.006) or p.t > 50:
                    p.next()
                return arm.descend(tgt, rot, -1.0, hold_z=self.bin_top + 0.06, xy_tol=0.006, max_speed=0.5)
            if n == "tr_close":
                if p.t == 0:
                    mem["grasp"] = arm.pos()
                    mem["rot"] = arm.rot()
                    mem["obj_z"] = trash[2]
                if p.t > 8:
                    p.next()
                return arm.action(mem["grasp"], mem["rot"], 1.0)
            if n == "tr_lift":
                tgt = np.array([*mem["grasp"][:2], SAFE_Z])
                if arm.pos()[2] > mem["grasp"][2] + 0.06 and trash[2] < mem["obj_z"] + 0.02:
                    self.retries += 1
                    p.go("tr_hover")
                    return arm.action(arm.pos() + np.array([0, 0, 0.02]), arm.rot(), -1.0)
                if arm.pos()[2] > SAFE_Z - 0.03 or p.t > 60:
                    p.next()
                return arm.action(tgt, mem["rot"], 1.0)
            if n == "tr_carry":
                dst = np.array(self.tr.trash_bin_pos)
                off = trash[:2] - arm.pos()[:2]
                tgt = np.array([*(dst[:2] - off), SAFE_Z])
                if self.near(trash[:2], dst[:2], 0.03) or p.t > 100:
                    p.next()
                return arm.action(tgt, mem["rot"], 1.0, max_speed=1.0)
            # tr_release
            if p.t == 0:
                mem["release"] = arm.pos()
            if p.t > 8:
                p.next()
            return arm.action(mem["release"], mem["rot"], -1.0)
        # hand-over ---------------------------------------------------------------------------------------------
        c, u = self.handle_center(), self.handle_axis()
        g = c - GRASP_OFFSET[1] * u
        rot = self.across_handle(arm, self.down[1])
        if n == "ho_wait":  # above the hand-over point, out of robot 0's way
            tgt = np.array([HANDOVER[0], HANDOVER[1] + 0.15, SAFE_Z + 0.12])
            ready = self.ph[0].name == "pay_wait" and self.ph[0].t > 15
            if ready:
                p.next()
            return arm.action(tgt, grip_rot(DOWN, np.array([1.0, 0.0, 0.0]), self.down[1]), -1.0, max_speed=1.0)
        if n == "ho_hover":
            tgt = g + np.array([0, 0, 0.05])  # not higher: the arm is near full stretch out here
            if (self.near(arm.pos(), tgt, 0.01) and arm.rot_err(rot) < 0.05 and p.t > 5) or p.t > 100:
                p.next()
            return arm.action(tgt, rot, -1.0, max_speed=0.8)
        if n == "ho_descend":
            tgt = g + np.array([0, 0, 0.003])
            if self.near(arm.pos(), tgt, 0.007) or p.t > 60:
                p.next()
            return arm.descend(tgt, rot, -1.0, hold_z=g[2] + 0.05, xy_tol=0.008, max_speed=0.3)
        if n == "ho_close":
            if p.t == 0:
                mem["grasp"] = arm.pos()
                mem["rot"] = arm.rot()
            if p.t > 10:
                mem["closed"] = True
                p.next()
            return arm.action(mem["grasp"], mem["rot"], 1.0)
        if n == "ho_hold":
            if self.m0.get("clear"):
                p.next()
            return arm.action(mem["grasp"], mem["rot"], 1.0)
        dst = np.array(self.tr.target_bin_pos)
        # centre the hammer's extent (handle end to head) over the bin centre
        centre = c + 0.0175 * u
        off = arm.pos() - centre
        if n == "ho_lift":
            tgt = np.array([*mem["grasp"][:2], SAFE_Z + 0.05])
            if arm.pos()[2] > tgt[2] - 0.03 or p.t > 40:
                p.next()
            return arm.action(tgt, mem["rot"], 1.0, max_speed=0.6)
        if n == "ho_carry":
            tgt = np.array([dst[0] + off[0], dst[1] + off[1], SAFE_Z + 0.05])
            if self.near(centre[:2], dst[:2], 0.015) or p.t > 150:
                p.next()
            return arm.action(tgt, mem["rot"], 1.0, max_speed=1.0 if p.t < 60 else 0.5)
        if n == "ho_lower":
            tgt = np.array([dst[0] + off[0], dst[1] + off[1], bin_z + 0.07 + off[2]])
            if c[2] < bin_z + 0.08 or p.t > 60:
                p.next()
            return arm.action(tgt, mem["rot"], 1.0, max_speed=0.5)
        if n == "ho_release":
            if p.t == 0:
                mem["release"] = arm.pos()
            if p.t > 8:
                p.next()
            return arm.action(mem["release"], mem["rot"], -1.0)
        return arm.action(mem["release"] + np.array([0, 0, 0.15]), mem["rot"], -1.0)


def _rot_about_z(a: float) -> FloatArray:
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def _cube_axis(mat: FloatArray, ref: FloatArray) -> FloatArray:
    """The cube's horizontal face normal nearest to `ref` (90-degree symmetry)."""
    x = mat[:, 0].copy()
    x[2] = 0.0
    x /= max(float(np.linalg.norm(x)), 1e-9)
    y = np.array([-x[1], x[0], 0.0])
    cands = [x, -x, y, -y]
    return max(cands, key=lambda v: float(np.dot(v, ref)))
