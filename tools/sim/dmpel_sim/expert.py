"""Scripted pick-and-place expert that reads the simulator's privileged state.

It solves goals made of one In/On predicate `(In|On OBJ TARGET)`: grasp OBJ
(boxes/bottles across their short axis, bowls by the rim), lift above
everything in the way, carry it so that OBJ (not the hand) is over TARGET,
lower, open.  Everything is computed from the MuJoCo model and state:
collision-geom boxes, body poses, the grip-site pose and the finger bodies.
"""

import numpy as np

from .bddl import BddlTask
from .errors import SimError
from .geometry import Box, collision_geoms, corners_of, planar_frame, points_of, rect_box_distance, subtree_bodies

SETTLE_STEPS = 10          # objects start slightly inside the table (mujoco 3.3.7)
HAND_HALF_OPEN = 0.105     # hand + open fingers footprint, along the finger axis
HAND_HALF_SIDE = 0.036     # ... and across it
MAX_OPENING = 0.075        # wider objects are grasped by a rim
POS_SCALE = 0.05           # OSC_POSE: action 1.0 = 5 cm position goal offset
ROT_SCALE = 0.5            # OSC_POSE: action 1.0 = 0.5 rad rotation goal offset
WRIST_ABOVE_GRIP = 0.21    # wrist centre above the grip site, hand pointing down
COMFORT_REACH = 0.60       # grasps beyond this shoulder-wrist distance are penalised
TAKEOVER_DESCEND_XY = 0.03  # take_over(): a hand this close (xy) to the grasp, below hover, descends


class NotSolvable(SimError):
    pass


def goal_of(bddl_text):
    goal = BddlTask(bddl_text).pick_place_goal()
    if goal is None:
        raise NotSolvable("goal is not a single In/On pick-and-place predicate")
    return goal


def _rot_to_axisangle(R):
    cos = np.clip((np.trace(R) - 1.0) / 2.0, -1.0, 1.0)
    ang = np.arccos(cos)
    if ang < 1e-6:
        return np.zeros(3)
    if np.pi - ang < 1e-4:
        # 180 degrees: axis from the diagonal
        axis = np.sqrt(np.maximum((np.diag(R) + 1.0) / 2.0, 0.0))
        k = int(np.argmax(axis))
        for j in range(3):
            if j != k and R[k, j] < 0:
                axis[j] = -axis[j]
        return axis / np.linalg.norm(axis) * ang
    axis = np.array([R[2, 1] - R[1, 2], R[0, 2] - R[2, 0], R[1, 0] - R[0, 1]])
    return axis / (2.0 * np.sin(ang)) * ang


class Scene:
    """Privileged view of one env: bodies, collision boxes, sites, the gripper."""

    def __init__(self, env):
        self.env = env
        self.m = env.sim.model._model
        self.d = env.sim.data._data
        m = self.m
        self.grip_site = m.site("gripper0_grip_site").id
        self.lf = m.body("gripper0_leftfinger").id
        self.rf = m.body("gripper0_rightfinger").id
        self.owners = {}
        for name in list(env.objects_dict) + list(env.fixtures_dict):
            root = env.obj_body_id.get(name) if hasattr(env, "obj_body_id") else None
            if root is None:
                root = m.body(name + "_main").id
            bodies = subtree_bodies(m, int(root))
            self.owners[name] = (int(root), collision_geoms(m, bodies))
        self.movable = set(env.objects_dict)
        base = m.body("robot0_base").id
        self.shoulder = self.d.xpos[base].copy() + np.array([0.0, 0.0, 0.333])

    def reach(self, grip_xyz):
        """Shoulder-to-wrist distance for a downward-pointing hand at grip_xyz.

        The Panda's elbow straightens (a singularity for OSC) near 0.70 m."""
        wrist = np.asarray(grip_xyz, dtype=float) + np.array([0.0, 0.0, WRIST_ABOVE_GRIP])
        return float(np.linalg.norm(wrist - self.shoulder))

    # ----- state readers
    def eef(self):
        return self.d.site_xpos[self.grip_site].copy(), self.d.site_xmat[self.grip_site].reshape(3, 3).copy()

    def finger_axis(self):
        v = self.d.xpos[self.lf] - self.d.xpos[self.rf]
        return v / (np.linalg.norm(v) + 1e-9)

    def finger_gap(self):
        return float(np.linalg.norm(self.d.xpos[self.lf] - self.d.xpos[self.rf]))

    def body_pos(self, name):
        return self.d.xpos[self.owners[name][0]].copy()

    def points(self, name):
        return corners_of(self.m, self.d, self.owners[name][1])

    def vertices(self, name):
        return points_of(self.m, self.d, self.owners[name][1])

    def boxes(self, exclude=()):
        out = []
        for name, (_, geoms) in self.owners.items():
            if name in exclude:
                continue
            for g in geoms:
                out.append(Box(corners_of(self.m, self.d, [g]), name))
        return out

    def site(self, name):
        sid = self.m.site(name).id
        return self.d.site_xpos[sid].copy(), self.d.site_xmat[sid].reshape(3, 3).copy(), self.m.site_size[sid].copy()


class PickPlaceExpert:
    """Closed-loop state machine; call `act()` once per control step."""

    def __init__(self, env, bddl_text, rng=None):
        self.env = env
        self.pred, self.obj, self.target = goal_of(bddl_text)
        self.scene = Scene(env)
        if self.obj not in self.scene.movable:
            raise NotSolvable(f"goal object '{self.obj}' is not a movable object")
        if self.target not in self.scene.owners and self.target not in env.object_sites_dict:
            raise NotSolvable(f"goal target '{self.target}' is unknown")
        self.rng = rng if rng is not None else np.random.default_rng(0)
        self.phase = "settle"
        self.t = 0
        self.phase_t = 0
        self.retries = 0
        self.done = False
        self.failed = None
        self.gripper = -1.0
        self._eef0_axes = None
        self._place_xy = None

    def take_over(self):
        """Start from the env as it stands (settled; e.g. where a policy left the arm)
        instead of from a fresh placement: plan as after settling, then enter the phase
        that the expert's own demos show in that state. A hand below the hover height
        and within TAKEOVER_DESCEND_XY of the grasp point descends straight to it (in a
        demo the hand there is descending: going back up to hover would label the same
        state with the opposite move); anywhere else it approaches."""
        pos, R = self.scene.eef()
        self._eef0_axes = self._finger_local()
        self.R_home = R.copy()
        self._plan_grasp()
        self._plan_hover()
        near = np.linalg.norm(pos[:2] - self.grasp_xy) < TAKEOVER_DESCEND_XY
        self._goto("descend" if near and pos[2] < self.hover_z else "approach")

    # ----- planning
    def _finger_local(self):
        pos, R = self.scene.eef()
        f_local = R.T @ self.scene.finger_axis()
        a_local = R.T @ np.array([0.0, 0.0, -1.0])
        return f_local, a_local

    def _desired_R(self, axis_xy):
        """Rotation with the approach axis down and the finger axis along axis_xy."""
        f_local, a_local = self._eef0_axes
        _, R = self.scene.eef()
        cur = R @ f_local
        y = np.array([axis_xy[0], axis_xy[1], 0.0])
        y /= np.linalg.norm(y)
        if np.dot(cur[:2], y[:2]) < 0:
            y = -y
        z = np.array([0.0, 0.0, -1.0])
        A = np.stack([y, z, np.cross(y, z)], axis=1)
        c = np.cross(f_local, a_local)
        B = np.stack([f_local, a_local, c / np.linalg.norm(c)], axis=1)
        return A @ B.T

    def _plan_grasp(self):
        sc = self.scene
        pts = sc.vertices(self.obj)
        lo, hi = pts.min(0), pts.max(0)
        center, long_ax, short_ax, hl, hs = planar_frame(pts)
        height = hi[2] - lo[2]
        obstacles = [b for b in sc.boxes(exclude=(self.obj,))]
        cands = []
        if 2 * hs > MAX_OPENING:
            # wide (bowl-like): grasp the rim, finger axis radial
            rel = pts[:, :2] - center
            ang = np.arctan2(rel[:, 1], rel[:, 0])
            rad = np.linalg.norm(rel, axis=1)
            for k in range(24):
                phi = 2 * np.pi * k / 24
                dphi = np.abs((ang - phi + np.pi) % (2 * np.pi) - np.pi)
                sector = dphi < np.radians(12)
                if not np.any(sector):
                    continue
                r = rad[sector].max() - 0.012
                gz = pts[sector, 2].max() - 0.018
                u = np.array([np.cos(phi), np.sin(phi)])
                p = center + r * u
                cands.append((p, u, gz, 0.0))
        else:
            gz = max(lo[2] + 0.015, hi[2] - 0.03)
            if height < 0.04:
                gz = lo[2] + 0.5 * height
            for off in (0.0, 0.3, -0.3, 0.55, -0.55):
                p = center + off * hl * long_ax
                cands.append((p, short_ax, gz, abs(off) * 0.01))
            if 2 * hl < MAX_OPENING - 0.01:
                cands.append((center, long_ax, gz, 0.005))
        _, R = sc.eef()
        cur_axis = (R @ self._eef0_axes[0])[:2]
        cur_axis = cur_axis / (np.linalg.norm(cur_axis) + 1e-9)
        # where the hand will be when the object is over the target (same yaw)
        body_xy = sc.body_pos(self.obj)[:2]
        txy = self._target_xy()
        surf = self._surface_z(txy, radius=0.0)
        best = None
        for p, u, z, pen in cands:
            yaw = np.arccos(min(1.0, abs(float(np.dot(cur_axis, u)))))
            pen = pen + 0.01 * yaw / (np.pi / 2) + 0.5 * max(0.0, sc.reach([p[0], p[1], z]) - COMFORT_REACH)
            clear = np.inf
            for b in obstacles:
                if b.hi[2] < z - 0.02:
                    continue
                clear = min(clear, rect_box_distance(p, u, HAND_HALF_OPEN, HAND_HALF_SIDE, b))
            if surf is not None:
                hand_t = txy + (p - body_xy)
                z_t = surf + (z - lo[2]) + 0.015
                for b in obstacles:
                    if b.owner == self.target or b.hi[2] < z_t - 0.02:
                        continue
                    clear = min(clear, rect_box_distance(hand_t, u, HAND_HALF_OPEN, HAND_HALF_SIDE, b))
            score = min(clear, 0.05) - pen
            if best is None or score > best[0]:
                best = (score, p, u, z)
        _, p, u, z = best
        self.grasp_xy = np.array(p)
        self.grasp_axis = np.array(u)
        self.grasp_z = float(z)
        self.obj_bottom_below_grip = float(z - lo[2])
        self.R_grasp = self._desired_R(u)

    def _target_xy(self):
        sc = self.scene
        if self.target in sc.owners:
            return sc.body_pos(self.target)[:2]
        pos, R, size = sc.site(self.target)
        if self.pred != "in":
            return pos[:2]
        if getattr(self, "_place_xy", None) is None:
            self._place_xy = self._open_spot_in_region(pos, R, size)
        return self._place_xy

    def _open_spot_in_region(self, pos, R, size):
        """A point of an In-region (world box as LIBERO's in_box sees it) that is
        open from above: the highest surface there lies inside the region.
        (An open drawer is partly still under the cabinet top.)"""
        half = np.abs(R @ size)
        top = pos[2] + half[2]
        pts = self.scene.vertices(self.obj)
        center, _, _, hl, hs = planar_frame(pts)
        foot = max(0.01, min(hs, 0.03))
        best = None
        n = 9
        for ix in range(n):
            for iy in range(n):
                fx, fy = (ix / (n - 1)) * 2 - 1, (iy / (n - 1)) * 2 - 1
                xy = pos[:2] + np.array([fx * max(0.0, half[0] - 0.012), fy * max(0.0, half[1] - 0.012)])
                surf = self._surface_z(xy, radius=foot)
                if surf is not None and surf > top - 0.005:
                    continue
                d = float(np.hypot(fx * half[0], fy * half[1]))
                if best is None or d < best[0]:
                    best = (d, xy)
        return pos[:2].copy() if best is None else best[1]

    def _surface_z(self, xy, radius=0.02):
        """Top of the highest collision box under xy (excluding the held object)."""
        best = None
        for b in self.scene.boxes(exclude=(self.obj,)):
            if (b.lo[0] - radius <= xy[0] <= b.hi[0] + radius) and (b.lo[1] - radius <= xy[1] <= b.hi[1] + radius):
                if best is None or b.hi[2] > best:
                    best = b.hi[2]
        return best

    def _path_top(self, a, b, margin=0.06):
        top = None
        lo = np.minimum(a, b) - margin
        hi = np.maximum(a, b) + margin
        for bx in self.scene.boxes(exclude=(self.obj,)):
            if bx.hi[0] < lo[0] or bx.lo[0] > hi[0] or bx.hi[1] < lo[1] or bx.lo[1] > hi[1]:
                continue
            # skip huge boxes (tables/cabinets) only if they are below the path anyway
            top = bx.hi[2] if top is None else max(top, bx.hi[2])
        return top

    # ----- control
    def _servo(self, target_pos, R_des, grip, gain=1.6, max_rot=1.0):
        pos, R = self.scene.eef()
        dp = (target_pos - pos) * gain / POS_SCALE
        n = np.linalg.norm(dp)
        if n > 1.0:
            dp /= n
        rot = _rot_to_axisangle(R_des @ R.T) * 1.5 / ROT_SCALE
        rn = np.linalg.norm(rot)
        if rn > max_rot:
            rot *= max_rot / rn
        return np.concatenate([dp, rot, [grip]]), np.linalg.norm(target_pos - pos), np.linalg.norm(_rot_to_axisangle(R_des @ R.T))

    def _goto(self, phase):
        self.phase = phase
        self.phase_t = 0

    def act(self):
        sc = self.scene
        self.t += 1
        self.phase_t += 1
        pos, R = sc.eef()
        if self.phase == "settle":
            if self._eef0_axes is None:
                self._eef0_axes = self._finger_local()
                self.R_home = R.copy()
            if self.phase_t >= SETTLE_STEPS:
                self._plan_grasp()
                self._plan_hover()
                self._goto("approach")
            return np.array([0, 0, 0, 0, 0, 0, -1.0])
        if self.phase == "approach":
            tgt = np.array([self.grasp_xy[0], self.grasp_xy[1], self.hover_z])
            a, e, er = self._servo(tgt, self.R_grasp, -1.0)
            if (e < 0.015 and er < 0.08) or self.phase_t > 60:
                self._goto("descend")
            return a
        if self.phase == "descend":
            tgt = np.array([self.grasp_xy[0], self.grasp_xy[1], self.grasp_z])
            a, e, er = self._servo(tgt, self.R_grasp, -1.0)
            if e < 0.008 or self.phase_t > 40:
                self._goto("close")
            return a
        if self.phase == "close":
            tgt = np.array([self.grasp_xy[0], self.grasp_xy[1], self.grasp_z])
            a, _, _ = self._servo(tgt, self.R_grasp, 1.0)
            gap = sc.finger_gap()
            moving = self.phase_t < 4 or abs(gap - getattr(self, "_last_gap", 0)) > 0.0005
            self._last_gap = gap
            if (not moving and self.phase_t >= 6) or self.phase_t > 20:
                self.obj_z0 = sc.body_pos(self.obj)[2]
                self._plan_carry()
                self._goto("lift")
            return a
        if self.phase == "lift":
            tgt = np.array([pos[0], pos[1], self.carry_z])
            tgt[:2] = self.grasp_xy
            a, e, _ = self._servo(tgt, self.R_grasp, 1.0)
            lifted = sc.body_pos(self.obj)[2] - self.obj_z0
            rose = pos[2] - self.grasp_z
            if rose > 0.05 and lifted < 0.5 * rose:
                return self._retry()
            if e < 0.02 or self.phase_t > 60:
                self.held_offset = sc.body_pos(self.obj)[:2] - pos[:2]
                self._goto("carry")
            return a
        if self.phase == "carry":
            txy = self._target_xy()
            off = sc.body_pos(self.obj)[:2] - pos[:2]
            tgt = np.array([txy[0] - off[0], txy[1] - off[1], self.carry_z])
            a, _, _ = self._servo(tgt, self.R_grasp, 1.0)
            err = np.linalg.norm(sc.body_pos(self.obj)[:2] - txy)
            if sc.body_pos(self.obj)[2] - self.obj_z0 < 0.02:
                return self._retry()
            if err < 0.008 or self.phase_t > 100:
                self._plan_release()
                self._goto("lower")
            return a
        if self.phase == "lower":
            txy = self._target_xy()
            off = sc.body_pos(self.obj)[:2] - pos[:2]
            tgt = np.array([txy[0] - off[0], txy[1] - off[1], self.release_z])
            a, e, _ = self._servo(tgt, self.R_grasp, 1.0)
            z_hist = getattr(self, "_zh", [])
            z_hist.append(pos[2])
            self._zh = z_hist[-6:]
            stalled = len(self._zh) == 6 and (self._zh[0] - self._zh[-1]) < 0.002 and self.phase_t > 8
            if abs(pos[2] - self.release_z) < 0.006 or stalled or self.phase_t > 60:
                self._goto("release")
            return a
        if self.phase == "reopen":
            if self.phase_t >= 8:
                self._plan_grasp()
                self._plan_hover()
                self._goto("approach")
            return np.array([0, 0, 0.6, 0, 0, 0, -1.0])
        if self.phase == "release":
            a = np.array([0, 0, 0, 0, 0, 0, -1.0])
            if self.phase_t >= 8:
                self._goto("retreat")
            return a
        if self.phase == "retreat":
            tgt = pos.copy()
            tgt[2] = self.release_z + 0.08
            a, _, _ = self._servo(tgt, self.R_grasp, -1.0)
            if self.phase_t >= 10:
                self.done = True
            return a
        raise AssertionError(self.phase)

    def _retry(self):
        self.retries += 1
        if self.retries > 2:
            self.done = True
            self.failed = "grasp failed"
            return np.array([0, 0, 0, 0, 0, 0, -1.0])
        self._goto("reopen")
        return np.array([0, 0, 0.6, 0, 0, 0, -1.0])

    def _plan_hover(self):
        pos, _ = self.scene.eef()
        top = self._path_top(pos[:2], self.grasp_xy, margin=0.04)
        z = self.grasp_z + 0.08
        if top is not None:
            z = max(z, top + 0.05)
        self.hover_z = z

    def _plan_carry(self):
        sc = self.scene
        pos, _ = sc.eef()
        txy = self._target_xy()
        top = self._path_top(pos[:2], txy)
        surf = self._surface_z(txy)
        top = max(t for t in (top, surf, pos[2] - self.obj_bottom_below_grip) if t is not None)
        self.carry_z = top + self.obj_bottom_below_grip + 0.04
        self.carry_z = max(self.carry_z, self.grasp_z + 0.08)

    def _plan_release(self):
        sc = self.scene
        txy = self._target_xy()
        surf = self._surface_z(txy, radius=0.0)
        pos, _ = sc.eef()
        obj_bottom = sc.points(self.obj)[:, 2].min()
        below = pos[2] - obj_bottom
        if surf is None:
            surf = obj_bottom - 0.05
        self.release_z = surf + below + 0.015
