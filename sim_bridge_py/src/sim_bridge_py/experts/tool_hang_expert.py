"""Scripted expert for robosuite ToolHang (one Panda, privileged state).

robosuite counts the task done when the hook frame stands in the stand's square tube (tip near the stand's
base, the rod between the tube walls) and the wrench hangs by its larger ring on the frame's horizontal bar
without touching the gripper.

frame: grasp its grip from above (the frame lies flat), lift, turn the gripper about its closing axis so
       the rod stands upright (closed loop on the frame's orientation), bring the rod tip over the tube, lower
       it in, open and back away.
tool:  grasp the wrench's grip from above, lift, turn it so that its ring (hole 1) stands across the bar
       beyond its free end, the ring's plane leaning steeply towards the rod and the handle hanging down and
       outwards; pass the ring's top over the small hook at the bar's end (the ring's bottom stays beyond the
       end), lower the ring's top onto the bar, swing the ring towards upright about its top so that its bottom
       passes under the bar, slide it a little inwards and open: the wrench drops onto the bar and hangs there.

All targets are closed loop on the objects' measured poses: the gripper is moved by the error of the held
object's point of interest (the frame's tip, the ring's centre) and turned by the held object's orientation
error, so the grasp offsets need not be known.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from ..arrays import FloatArray
from .robosuite_experts import _axis_angle, _StateMachineExpert

UP = np.array([0.0, 0.0, 1.0])
TILT_HOOK = math.radians(55.0)  # the ring's plane leans this far from vertical while passing the hook
TILT_SLIDE = math.radians(30.0)  # ... and this far while sliding along the bar
SAFE_Z = 1.17  # above the frame's bar once the frame stands in the stand


def _yaw_rot(a: float) -> FloatArray:
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def _down_rot(closing: FloatArray) -> FloatArray:
    """Gripper pointing down (site z = -world z) with its fingers closing along the horizontal `closing`."""
    z = -UP
    x = closing - np.dot(closing, z) * z
    x /= np.linalg.norm(x)
    return np.column_stack([x, np.cross(z, x), z])


PHASES = ["f_hover", "f_descend", "f_close", "f_lift", "f_turn", "f_over", "f_lower", "f_release", "f_back", "f_up",
          "t_hover", "t_descend", "t_close", "t_lift", "t_turn", "t_above", "t_over_hook", "t_down", "t_swing",
          "t_slide", "t_release", "t_back"]


class ToolHangExpert(_StateMachineExpert):
    name = "tool_hang_expert"

    def setup(self) -> None:
        e = self.env.env
        m = e.sim.model
        self.frame_id = e.obj_body_id["frame"]
        self.tool_id = e.obj_body_id["tool"]
        self.site = dict(e.obj_site_id)
        self.frame_grip = m.geom_name2id("frame_grip_frame")
        self.bar_geom = m.geom_name2id("frame_horizontal_frame")
        self.walls = [m.geom_name2id(f"stand_wall{i}") for i in range(4)]
        self.wall_half_h = float(m.geom_size[self.walls[0]][2])
        self.table_z = float(e.table_offset[2])
        self.ring_r = float(e.tool_args["inner_radius_1"])
        self.frame_t = float(e.frame_args["frame_thickness"])
        self.hook_h = float(e.frame_args["hook_height"])

    @property
    def pname(self) -> str:
        return PHASES[self.phase]

    def go(self, name: str) -> None:
        self.phase = PHASES.index(name)
        self.t_phase = -1

    def end_episode(self) -> dict[str, Any]:
        return {"final_phase": self.pname, "retries": self.retries}

    # state -------------------------------------------------------------------------------------------------
    def spos(self, name: str) -> FloatArray:
        return np.array(self.env.env.sim.data.site_xpos[self.site[name]])

    def gpos(self, gid: int) -> FloatArray:
        return np.array(self.env.env.sim.data.geom_xpos[gid])

    def tube(self) -> tuple[FloatArray, float]:
        """Centre (xy) of the stand's tube and the z of its top."""
        ps = np.array([self.gpos(w) for w in self.walls])
        return ps[:, :2].mean(axis=0), float(ps[:, 2].mean()) + self.wall_half_h

    def frame_rot(self) -> FloatArray:
        return self.body_rot(self.frame_id)

    def tool_rot(self) -> FloatArray:
        return self.body_rot(self.tool_id)

    def bar_dir(self) -> FloatArray:
        """Unit vector along the bar from the rod to its free end (horizontal once the frame is up)."""
        d = self.spos("frame_hang_site") - self.spos("frame_intersection_site")
        return np.asarray(d / np.linalg.norm(d))

    # -------------------------------------------------------------------------------------------------------
    def step(self) -> FloatArray:
        if self.pname.startswith("f_"):
            return self.frame_step()
        return self.tool_step()

    def frame_step(self) -> FloatArray:
        arm, n, mem, t = self.arms[0], self.pname, self.memo, self.t_phase
        fr = self.frame_rot()
        rod = fr[:, 2]  # from the tip towards the bar
        grip = self.gpos(self.frame_grip) + 0.01 * rod  # upper part of the grip: keeps the fingers off the tube
        if n in ("f_hover", "f_descend"):
            closing = np.cross(UP, rod)
            rot = _down_rot(closing)
            if np.dot(rot[:, 0], self.down_rot[:, 0]) < 0:  # of the two finger orientations, the nearer
                rot = _down_rot(-closing)
            if n == "f_hover":
                tgt = grip + np.array([0, 0, 0.08])
                if (self.near(arm.pos(), tgt, 0.01) and arm.rot_err(rot) < 0.05 and t > 5) or t > 80:
                    self.go("f_descend")
                return arm.action(tgt, rot, -1.0, max_speed=1.0)
            tgt = grip.copy()
            if self.near(arm.pos(), tgt, 0.006) or t > 50:
                self.go("f_close")
            return arm.descend(tgt, rot, -1.0, hold_z=grip[2] + 0.08, xy_tol=0.006, max_speed=0.4)
        if n == "f_close":
            if t == 0:
                mem["grasp"], mem["rot"], mem["obj_z"] = arm.pos(), arm.rot(), grip[2]
            if t > 10:
                self.go("f_lift")
            return arm.action(mem["grasp"], mem["rot"], 1.0)
        if n == "f_lift":
            tgt = mem["grasp"] + np.array([0, 0, 0.15])
            if arm.pos()[2] > mem["grasp"][2] + 0.06 and grip[2] < mem["obj_z"] + 0.02:
                self.retries += 1
                self.go("f_hover")
                return arm.action(arm.pos() + np.array([0, 0, 0.02]), arm.rot(), -1.0)
            if arm.pos()[2] > tgt[2] - 0.02 or t > 50:
                mem["frame_goal"] = self.plan_frame_goal()
                self.go("f_turn")
            return arm.action(tgt, mem["rot"], 1.0)
        # upright: rotate the gripper by the frame's orientation error
        err = mem["frame_goal"] @ fr.T
        rot = err @ arm.rot()
        tube_xy, tube_top = self.tube()
        tip = self.spos("frame_tip_site")
        if n == "f_turn":
            tgt = mem["grasp"] + np.array([0, 0, 0.15])
            if np.linalg.norm(_axis_angle(err)) < 0.15 or t > 80:
                self.go("f_over")
            return arm.action(tgt, rot, 1.0, max_rot=0.8)
        if n == "f_over":
            want = np.array([*tube_xy, tube_top + 0.02])
            tgt = arm.pos() + (want - tip)
            if tip[2] < tube_top + 0.005:  # up first: the tip must not sweep into the stand
                tgt[:2] = arm.pos()[:2]
            if (self.near(tip, want, 0.005) and np.linalg.norm(_axis_angle(err)) < 0.03) or t > 120:
                self.go("f_lower")
            return arm.action(tgt, rot, 1.0, max_speed=0.8 if t < 50 else 0.3)
        if n == "f_lower":
            # keep the tip centred over the tube while going down
            tgt = np.array([*(arm.pos()[:2] + tube_xy - tip[:2]), arm.pos()[2] - 0.03])
            if t % 10 == 0:
                stalled = t > 0 and tip[2] > mem.get("tip_z", 1e9) - 0.002
                mem["tip_z"] = tip[2]
            else:
                stalled = False
            # deep enough: the frame slides down the rest of the way by itself once released
            if tip[2] < self.table_z + 0.05 or (stalled and tip[2] < tube_top - 0.08) or t > 120:
                self.go("f_release")
            return arm.action(tgt, rot, 1.0, max_speed=0.35)
        if n == "f_release":
            if t == 0:
                mem["release"], mem["rot"] = arm.pos(), arm.rot()
            if t > 10:
                self.go("f_back")
            return arm.action(mem["release"], mem["rot"], -1.0)
        back = mem["release"] - 0.1 * mem["rot"][:, 2]
        if n == "f_back":  # back off along the approach axis (the open fingers slide off the rod) ...
            if self.near(arm.pos(), back, 0.03) or t > 30:
                self.go("f_up")
            return arm.action(back, mem["rot"], -1.0, max_speed=1.0)
        # ... then up, clear of the bar
        tgt = np.array([back[0], back[1], SAFE_Z])
        if arm.pos()[2] > SAFE_Z - 0.03 or t > 40:
            self.go("t_hover")
        return arm.action(tgt, mem["rot"], -1.0, max_speed=0.6)

    def plan_frame_goal(self) -> FloatArray:
        """Upright frame orientation (rod along +z, bar along a world axis) nearest to the present one, with
        the gripper's approach axis not pointing back towards the robot."""
        fr = self.frame_rot()
        g = self.arms[0].rot()
        best: tuple[float, FloatArray] | None = None
        for k in range(4):
            goal = _yaw_rot(k * math.pi / 2)
            err = goal @ fr.T
            angle = float(np.linalg.norm(_axis_angle(err)))
            approach = (err @ g)[:, 2]
            cost = angle + (2.0 if approach[0] < -0.3 else 0.0)
            if best is None or cost < best[0]:
                best = (cost, goal)
        assert best is not None
        return best[1]

    # -------------------------------------------------------------------------------------------------------
    def tool_step(self) -> FloatArray:
        arm, n, mem, t = self.arms[0], self.pname, self.memo, self.t_phase
        tr = self.tool_rot()
        tool = self.body_pos(self.tool_id)
        hx = tr[:, 0]  # along the handle, from the ring (hole 1) towards hole 2
        grip = tool + 0.02 * hx  # a little away from the ring
        if n in ("t_hover", "t_descend"):
            closing = np.cross(UP, hx)
            rot = _down_rot(closing)
            if np.dot(rot[:, 0], self.down_rot[:, 0]) < 0:
                rot = _down_rot(-closing)
            if n == "t_hover":
                tgt = grip + np.array([0, 0, 0.08])
                if np.linalg.norm(tgt[:2] - arm.pos()[:2]) > 0.05:  # travel above the frame's bar
                    tgt[2] = max(tgt[2], SAFE_Z)
                if (self.near(arm.pos(), tgt, 0.01) and arm.rot_err(rot) < 0.05 and t > 5) or t > 100:
                    self.go("t_descend")
                return arm.action(tgt, rot, -1.0, max_speed=1.0)
            tgt = grip + np.array([0, 0, 0.002])
            if self.near(arm.pos(), tgt, 0.006) or t > 50:
                self.go("t_close")
            return arm.descend(tgt, rot, -1.0, hold_z=grip[2] + 0.08, xy_tol=0.006, max_speed=0.4)
        if n == "t_close":
            if t == 0:
                mem["grasp"], mem["rot"], mem["obj_z"] = arm.pos(), arm.rot(), tool[2]
            if t > 10:
                self.go("t_lift")
            return arm.action(mem["grasp"], mem["rot"], 1.0)
        if n == "t_lift":
            tgt = mem["grasp"] + np.array([0, 0, 0.2])
            if arm.pos()[2] > mem["grasp"][2] + 0.06 and tool[2] < mem["obj_z"] + 0.02:
                self.retries += 1
                self.go("t_hover")
                return arm.action(arm.pos() + np.array([0, 0, 0.02]), arm.rot(), -1.0)
            if arm.pos()[2] > tgt[2] - 0.03 or t > 60:
                mem["face"] = self.plan_ring_face()
                self.go("t_turn")
            return arm.action(tgt, mem["rot"], 1.0)
        b = self.bar_dir()
        b[2] = 0.0
        b /= np.linalg.norm(b)
        # the ring's tilt: steep while its top passes over the hook (its bottom then stays beyond the bar's end),
        # then swung towards upright about its top so that its bottom passes under the bar
        if n == "t_swing":
            tilt = TILT_HOOK + (TILT_SLIDE - TILT_HOOK) * min(1.0, t / 30.0)
        else:
            tilt = TILT_SLIDE if n in ("t_slide", "t_release", "t_back") else TILT_HOOK
        goal = self.ring_goal(b, tilt, mem["face"])
        err = goal @ tr.T
        rot = err @ arm.rot()
        ring = self.spos("tool_hole1_center")
        end = self.spos("frame_hang_site")  # bar centre line at its free end
        top_dir = math.sin(tilt) * (-b) + math.cos(tilt) * UP  # ring centre -> its top (in the plane)

        def ring_at(s_top: float, h_top: float) -> FloatArray:
            """Ring centre placing the ring's inner top `s_top` inwards of the bar's end, `h_top` above its axis."""
            return np.asarray(end - s_top * b + h_top * UP - self.ring_r * top_dir)

        half_t = self.frame_t / 2
        over_hook = half_t + self.hook_h + 0.009
        s_top, h_low = self.frame_t + 0.0045, half_t + 0.004
        if n == "t_turn":  # turn while moving to a point well beyond the bar's end and above it
            want = end + 0.04 * b + 0.04 * UP
            tgt = arm.pos() + (want - ring)
            if (self.near(ring, want, 0.02) and np.linalg.norm(_axis_angle(err)) < 0.08) or t > 50:
                self.go("t_above")
            return arm.action(tgt, rot, 1.0, max_speed=0.8, max_rot=0.8)
        if n == "t_above":  # ring outside the bar's end, its top above the hook
            want = ring_at(-0.01, over_hook + 0.005)
            tgt = arm.pos() + (want - ring)
            if (self.near(ring, want, 0.004) and np.linalg.norm(_axis_angle(err)) < 0.05) or t > 40:
                self.go("t_over_hook")
            return arm.action(tgt, rot, 1.0, max_speed=0.25)
        if n == "t_over_hook":  # slide in until the ring's top is past the hook
            want = ring_at(s_top, over_hook)
            tgt = arm.pos() + (want - ring)
            if self.near(ring, want, 0.002) or t > 30:
                self.go("t_down")
            return arm.action(tgt, rot, 1.0, max_speed=0.2)
        if n == "t_down":  # lower the ring's top just above the bar
            want = ring_at(s_top, h_low)
            tgt = arm.pos() + (want - ring)
            if self.near(ring, want, 0.002) or t > 30:
                self.go("t_swing")
            return arm.action(tgt, rot, 1.0, max_speed=0.2)
        if n == "t_swing":  # turn the ring about its top: its bottom swings in under the bar
            want = ring_at(s_top, h_low)
            tgt = arm.pos() + (want - ring)
            if t > 40:
                self.go("t_slide")
            return arm.action(tgt, rot, 1.0, max_speed=0.2)
        if n == "t_slide":  # slide the ring inwards along the bar
            want = ring_at(s_top + 0.025, h_low)
            tgt = arm.pos() + (want - ring)
            if self.near(ring, want, 0.003) or t > 20:
                self.go("t_release")
            return arm.action(tgt, rot, 1.0, max_speed=0.2)
        if n == "t_release":
            if t == 0:
                mem["release"], mem["rot"] = arm.pos(), arm.rot()
            if t > 10:
                self.go("t_back")
            return arm.action(mem["release"], mem["rot"], -1.0)
        back = mem["release"] - 0.08 * mem["rot"][:, 2]
        return arm.action(back, mem["rot"], -1.0, max_speed=0.4)

    def ring_goal(self, b: FloatArray, tilt: float, face: float) -> FloatArray:
        """Tool orientation with the ring's plane across the bar, leaning `tilt` from vertical towards the rod,
        the handle (tool x) pointing down and outwards from the ring; `face` picks the sign of the ring axis."""
        x = math.sin(tilt) * b - math.cos(tilt) * UP
        z = face * (math.cos(tilt) * b + math.sin(tilt) * UP)
        return np.column_stack([x, np.cross(z, x), z])

    def plan_ring_face(self) -> float:
        """Of the two ring faces (tool z = +-axis), the one needing the smaller turn from the present."""
        b = self.bar_dir()
        b[2] = 0.0
        b /= np.linalg.norm(b)
        tr = self.tool_rot()
        angles = {f: float(np.linalg.norm(_axis_angle(self.ring_goal(b, TILT_HOOK, f) @ tr.T))) for f in (1.0, -1.0)}
        return min(angles, key=lambda f: angles[f])
