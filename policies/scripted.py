"""A privileged-state scripted pick-and-place baseline (reads simulator ground truth, no images).

It reads ``obs["privileged"]`` (the BDDL goal and every object's world pose, see ``bench.env``)
and, for the first ``on`` / ``in`` goal ``(pred, A, B)``, runs a closed-loop state machine::

    approach  -> hover above A's grasp point
    descend   -> down to the grasp point
    grasp     -> close the gripper until the fingers stop moving
    lift      -> up to the carry height (checks that A came along; else regrasps)
    transport -> move so that A (its live position, not the gripper's) is above B
    lower     -> down until A's bottom is just above B's top (``on``) or inside it (``in``)
    release   -> open the gripper
    retreat   -> back up, then hold still

Non-obvious behaviours:
- The orientation is held at the episode's first one (gripper down), turned about z only by the
  grasp's yaw, with a small rotation correction (OSC deltas otherwise let it drift).
- Object heights come from a small table of LIBERO object sizes (``GEOMETRY``, by the name with
  its ``_N`` suffix stripped); positions are body origins, which for bowls and plates is their
  bottom and for the floor objects their centre. Unknown objects get a generic guess.
- Bowls (wider than the gripper's 8 cm) are grasped by the rim with the fingers only
  ``RIM_OPENING`` apart. Four rim grasps (fingers closing along y or x, either side) are ranked
  by the room to the other objects and by reach (the base is estimated from the first eef
  position); a grasp that is blocked, out of reach or loses the bowl moves on to the next one
  (at most ``MAX_RETRIES`` times). Other objects are grasped at their centre, fingers along y.
- ``in`` goals name a region (``basket_1_contain_region``); the container is the object whose
  name the region starts with (``basket_1``).
- Phase changes depend only on observations (distances, finger motion, progress), never on how
  many rows of a chunk were executed, so any ``replan_steps`` works (the rim-opening gripper
  steps assume the first rows of a chunk are executed); call-count timeouts only guard stalls.
  The policy is deterministic.
- Goals it cannot do (open/close/turn_on/..., or no ``on``/``in`` goal at all) make it hold still
  with the gripper open. Multi-goal tasks get only their first ``on``/``in`` goal attempted.
- Known weak spot: a bowl inside an open drawer (libero_spatial task 4) usually fails: the
  drawer's walls leave little room for the fingers and the drawer itself is not in the state.
"""

from __future__ import annotations

import re

import numpy as np

from policies.base import EpisodeInfo, Policy

POS_SCALE = 0.05  # m per unit of position action
ROT_SCALE = 0.5  # rad per unit of rotation action
# name (without _N) -> (bottom dz, top dz, grasp dz) relative to the body origin, metres
GEOMETRY = {
    "akita_black_bowl": (0.0, 0.052, 0.032),
    "black_bowl": (0.0, 0.052, 0.032),
    "white_bowl": (0.0, 0.052, 0.032),
    "bowl": (0.0, 0.052, 0.032),
    "plate": (-0.003, 0.016, 0.005),
    "glazed_rim_porcelain_ramekin": (0.0, 0.043, 0.025),
    "cookies": (-0.009, 0.009, 0.0),
    "basket": (0.005, 0.146, 0.1),
    "alphabet_soup": (-0.038, 0.038, 0.012),
    "tomato_sauce": (-0.038, 0.038, 0.012),
    "ketchup": (-0.073, 0.073, 0.035),
    "salad_dressing": (-0.073, 0.073, 0.035),
    "bbq_sauce": (-0.055, 0.052, 0.025),
    "milk": (-0.07, 0.061, 0.025),
    "orange_juice": (-0.07, 0.061, 0.025),
    "cream_cheese": (-0.009, 0.009, 0.002),
    "butter": (-0.009, 0.009, 0.002),
    "chocolate_pudding": (-0.013, 0.014, 0.004),
}
DEFAULT_GEOMETRY = (-0.03, 0.05, 0.0)
RADII = {"wooden_cabinet": 0.15, "flat_stove": 0.1, "plate": 0.07, "basket": 0.08,
         "akita_black_bowl": 0.055, "glazed_rim_porcelain_ramekin": 0.045}
RIM_GRASPED = ("bowl",)  # name fragments grasped by the rim
BOWL_RIM = 0.047  # m from the bowl's centre to the middle of its wall
RIM_OPENING = 0.05  # m between the fingers when grasping a rim
GRIP_STEP = 0.009  # m of finger opening per gripper command step (Panda, robosuite speed)
MAX_RETRIES = 3
# LIBERO's Panda starts 0.45 m in front of its base (facing +x) in every scene; the arm gets
# unreliable beyond REACH m (horizontal) from the base, so far grasps are ranked last.
BASE_FROM_EEF0 = np.array([0.45, 0.0])
REACH = 0.78
OPEN, CLOSE = -1.0, 1.0
PHASES = ("approach", "descend", "grasp", "lift", "transport", "lower", "release", "retreat",
          "done", "idle")


def base_name(name: str) -> str:
    return re.sub(r"_\d+$", "", name)


def geometry(name: str) -> tuple[float, float, float]:
    return GEOMETRY.get(base_name(name), DEFAULT_GEOMETRY)


def container_of(region: str, objects: dict) -> str | None:
    """'basket_1_contain_region' -> 'basket_1' (the longest object name the region starts with)."""
    if region in objects:
        return region
    hits = [n for n in objects if region.startswith(n + "_")]
    return max(hits, key=len) if hits else None


def pick_place_goal(goal: list, objects: dict) -> tuple[str, str, str] | None:
    """The first ('on'|'in', A, B) goal whose objects are both known, B resolved to an object."""
    for g in goal:
        if len(g) == 3 and str(g[0]).lower() in ("on", "in"):
            a, b = g[1], container_of(g[2], objects)
            if a in objects and b is not None and b != a:
                return str(g[0]).lower(), a, b
    return None


def radius(name: str) -> float:
    """Rough footprint radius (m) of an object, for keeping the fingers clear of it."""
    return RADII.get(base_name(name), 0.04)


def quat_xyzw_to_mat(q) -> np.ndarray:
    x, y, z, w = np.asarray(q, dtype=np.float64) / np.linalg.norm(q)
    return np.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
        [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
        [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
    ])


def rotation_error(r_goal: np.ndarray, r_now: np.ndarray) -> np.ndarray:
    """Axis-angle vector (world frame) rotating r_now to r_goal (small-angle form, as OSC)."""
    return 0.5 * sum(np.cross(r_now[:, i], r_goal[:, i]) for i in range(3))


class ScriptedPolicy(Policy):
    """Privileged pick-and-place state machine for LIBERO ``on``/``in`` goals (see module doc)."""

    name = "scripted"
    needs_images = False
    image_size = 64

    @classmethod
    def check_config(cls, config: dict) -> None:
        if int(config.get("chunk", 5)) < 1:
            raise ValueError(f"chunk must be >= 1, got {config.get('chunk')}")

    def __init__(self, chunk: int = 5, gain: float = 0.8, hover: float = 0.08,
                 clearance: float = 0.06, tol: float = 0.008):
        super().__init__(chunk=int(chunk), gain=float(gain), hover=float(hover),
                         clearance=float(clearance), tol=float(tol))
        self.check_config({"chunk": chunk})
        self.chunk, self.gain = int(chunk), float(gain)
        self.hover, self.clearance, self.tol = float(hover), float(clearance), float(tol)
        self.reset(None)

    # --- state ----------------------------------------------------------------------------
    def reset(self, episode: EpisodeInfo | None) -> None:
        self.phase = "approach"
        self.task: tuple[str, str, str] | None = None
        self.started = False
        self.calls_in_phase = 0
        self.r_base: np.ndarray | None = None  # the episode's first orientation
        self.r0: np.ndarray | None = None  # the orientation held: r_base turned by the grasp yaw
        self.candidates: list[tuple[float, np.ndarray]] = []  # (yaw, grasp point - A's xy)
        self.cand = 0
        self.grasp_offset: np.ndarray | None = None  # A's position relative to the eef, held
        self.carry_z = 0.0
        self.prev_width: float | None = None
        self.prev_z: float | None = None
        self.prev_dist: float | None = None
        self.prev_a: np.ndarray | None = None
        self.stuck = 0
        self.retries = 0
        self.history: list[str] = []

    def _goto(self, phase: str) -> None:
        self.phase, self.calls_in_phase = phase, 0
        self.prev_z = self.prev_dist = self.prev_width = self.prev_a = None
        self.stuck = 0
        self.history.append(phase)

    # --- geometry helpers -----------------------------------------------------------------
    def _grasp_point(self, objects: dict) -> np.ndarray:
        _, a, _ = self.task
        p = np.array(objects[a]["pos"], dtype=np.float64)
        p[2] += geometry(a)[2]
        if any(f in base_name(a) for f in RIM_GRASPED):
            p[:2] += self.candidates[self.cand][1]
        return p

    def _plan_grasps(self, objects: dict, eef0: np.ndarray) -> list[tuple[float, np.ndarray]]:
        """Grasps to try, best first: (yaw, xy offset from A's centre). Rim-grasped objects get
        four (fingers closing along y or x, on either side of the rim), ranked by the room to the
        other objects; a config ``yaw_deg``/``side`` narrows them."""
        _, a, _ = self.task
        if not any(f in base_name(a) for f in RIM_GRASPED):
            return [(0.0, np.zeros(2))]
        pa = np.array(objects[a]["pos"][:2], dtype=np.float64)
        yaws = [0.0, np.pi / 2]
        if self.config.get("yaw_deg") is not None:
            yaws = [np.radians(float(self.config["yaw_deg"]))]
        sides = [1.0, -1.0] if self.config.get("side") is None else [float(self.config["side"])]
        scored = []
        for yaw in yaws:
            for s in sides:
                off = s * BOWL_RIM * np.array([-np.sin(yaw), np.cos(yaw)])
                g = pa + off
                rooms = [np.linalg.norm(np.array(o["pos"][:2]) - g) - radius(n)
                         for n, o in objects.items() if n != a]
                reach = np.linalg.norm(g - (eef0[:2] - BASE_FROM_EEF0))
                score = (min(rooms) if rooms else 1.0) - 2.0 * max(0.0, reach - REACH)
                scored.append((-round(score, 4), len(scored), yaw, off))
        return [(float(y), off) for _, _, y, off in sorted(scored, key=lambda t: t[:2])]

    def _select(self, i: int) -> None:
        self.cand = i % len(self.candidates)
        yaw = self.candidates[self.cand][0]
        c, si = np.cos(yaw), np.sin(yaw)
        self.r0 = np.array([[c, -si, 0], [si, c, 0], [0, 0, 1]]) @ self.r_base

    # --- control --------------------------------------------------------------------------
    def _action(self, obs: dict, target: np.ndarray, grip: float, speed: float = 1.0) -> np.ndarray:
        err = np.asarray(target, dtype=np.float64) - obs["eef_pos"]
        a = np.zeros(7)
        a[:3] = np.clip(self.gain * err / POS_SCALE, -speed, speed)
        if self.r0 is not None:
            rerr = rotation_error(self.r0, quat_xyzw_to_mat(obs["eef_quat"]))
            a[3:6] = np.clip(0.5 * rerr / ROT_SCALE, -0.5, 0.5)
        out = np.tile(a, (self.chunk, 1))
        out[:, 6] = grip
        return out

    def act(self, obs: dict) -> np.ndarray:
        priv = obs.get("privileged") or {}
        objects = priv.get("objects") or {}
        if not self.started:
            self.started = True
            self.r_base = self.r0 = quat_xyzw_to_mat(obs["eef_quat"])
            self.task = pick_place_goal(priv.get("goal") or [], objects)
            if self.task is None:
                self._goto("idle")
            else:
                self.candidates = self._plan_grasps(objects, np.asarray(obs["eef_pos"]))
                self._select(0)
                self.history.append("approach")
        if self.phase in ("idle", "done") or self.task is None:
            a = np.zeros((self.chunk, 7))
            a[:, 6] = OPEN
            if self.phase == "done" and self.r0 is not None:
                a = self._action(obs, obs["eef_pos"], OPEN)
            return a
        self.calls_in_phase += 1
        return getattr(self, "_" + self.phase)(obs, objects)

    # --- phases ---------------------------------------------------------------------------
    def _stalled(self, z: float) -> bool:
        """True when the eef stopped moving down (touching something) for one call."""
        stalled = self.prev_z is not None and abs(self.prev_z - z) < 0.002
        self.prev_z = z
        return stalled

    def _rim(self) -> bool:
        return any(f in base_name(self.task[1]) for f in RIM_GRASPED)

    def _pregrasp_grip(self, obs) -> float | np.ndarray:
        """Gripper command(s) before a grasp: fully open, or, for rim grasps, RIM_OPENING so the
        outer finger stays close to the wall (drawers, neighbours). robosuite's Panda gripper
        integrates sign(command) with a lag, so 0 holds the fingers: once the fingers have come
        to rest, a few rows step them towards the opening and the rest of the chunk holds."""
        if not self._rim():
            return OPEN
        width = float(obs["gripper_qpos"][0] - obs["gripper_qpos"][1])
        moving = self.prev_width is not None and abs(self.prev_width - width) > 0.001
        self.prev_width = width
        err = width - RIM_OPENING
        rows = np.zeros(self.chunk)
        if not moving and abs(err) > 0.005:
            n = int(min(self.chunk, max(1, round(abs(err) / GRIP_STEP))))
            rows[:n] = np.sign(err)  # narrower: close (+), wider: open (-)
        return rows

    def _approach(self, obs, objects):
        g = self._grasp_point(objects)
        eef = obs["eef_pos"]
        hover_z = g[2] + self.hover
        dxy = np.linalg.norm(g[:2] - eef[:2])
        # stay high until above A, so nothing in the way is swept
        z = max(hover_z, eef[2]) if dxy > 0.04 else hover_z
        target = np.array([g[0], g[1], z])
        rerr = np.linalg.norm(rotation_error(self.r0, quat_xyzw_to_mat(obs["eef_quat"])))
        if dxy < 1.5 * self.tol and abs(eef[2] - hover_z) < 0.02 and rerr < 0.08:
            self._goto("descend")
            return self._descend(obs, objects)
        dist = float(np.linalg.norm(target - eef))
        if self.prev_dist is not None and self.prev_dist - dist < 0.003 and \
                self.calls_in_phase > 3:
            self.stuck += 1
        else:
            self.stuck = 0
        self.prev_dist = dist
        if self.stuck >= 2 or self.calls_in_phase > 16:  # cannot get there: next grasp
            return self._regrasp(obs, objects)
        return self._action(obs, target, self._pregrasp_grip(obs))

    def _descend(self, obs, objects):
        g = self._grasp_point(objects)
        eef = obs["eef_pos"]
        dz = eef[2] - g[2]
        stalled = self._stalled(eef[2]) and self.calls_in_phase > 1
        if stalled and dz > 0.015:  # blocked above the grasp point: try the next grasp
            return self._regrasp(obs, objects)
        if (dz < 0.006 and np.linalg.norm(g[:2] - eef[:2]) < 1.5 * self.tol) or stalled \
                or self.calls_in_phase > 12:
            self._goto("grasp")
            return self._grasp(obs, objects)
        return self._action(obs, g, self._pregrasp_grip(obs), speed=0.6 if dz < 0.04 else 1.0)

    def _grasp(self, obs, objects):
        width = float(obs["gripper_qpos"][0] - obs["gripper_qpos"][1])
        settled = self.prev_width is not None and abs(self.prev_width - width) < 0.0008
        self.prev_width = width
        if (settled and self.calls_in_phase >= 3) or self.calls_in_phase > 6:
            _, a, b = self.task
            self.grasp_offset = np.array(objects[a]["pos"]) - obs["eef_pos"]
            ga, gb = geometry(a), geometry(b)
            a_bottom_below_eef = -(self.grasp_offset[2] + ga[0])  # eef z - A bottom z
            b_top = objects[b]["pos"][2] + gb[1]
            a_bottom_now = objects[a]["pos"][2] + ga[0]
            self.carry_z = max(b_top + self.clearance, a_bottom_now + 0.05) + a_bottom_below_eef
            self._goto("lift")
            return self._lift(obs, objects)
        hold = obs["eef_pos"].copy()
        return self._action(obs, hold, CLOSE)

    def _holding(self, obs, objects) -> bool:
        _, a, _ = self.task
        off = np.array(objects[a]["pos"]) - obs["eef_pos"]
        width = float(obs["gripper_qpos"][0] - obs["gripper_qpos"][1])
        return np.linalg.norm(off - self.grasp_offset) < 0.03 and width > 0.002

    def _regrasp(self, obs, objects):
        """Open, back off upwards and try the next grasp candidate (at most MAX_RETRIES)."""
        self.retries += 1
        self._goto("approach" if self.retries <= MAX_RETRIES else "done")
        self._select(self.cand + 1)
        target = obs["eef_pos"] + [0, 0, 0.05]
        return self._action(obs, target, OPEN)

    def _lift(self, obs, objects):
        eef = obs["eef_pos"]
        if self.calls_in_phase > 1 and not self._holding(obs, objects):
            return self._regrasp(obs, objects)
        if self._stalled(eef[2]) and self.calls_in_phase > 2 and eef[2] < self.carry_z - 0.03:
            return self._regrasp(obs, objects)  # caught under something
        if eef[2] > self.carry_z - 0.02 or self.calls_in_phase > 10:
            self._goto("transport")
            return self._transport(obs, objects)
        return self._action(obs, [eef[0], eef[1], self.carry_z], CLOSE)

    def _transport(self, obs, objects):
        _, a, b = self.task
        eef = obs["eef_pos"]
        if not self._holding(obs, objects):
            return self._regrasp(obs, objects)
        pa = np.array(objects[a]["pos"][:2], dtype=np.float64)
        d = np.array(objects[b]["pos"][:2]) - pa
        moving = self.prev_a is None or np.linalg.norm(pa - self.prev_a) > 0.004
        self.prev_a = pa
        close = np.linalg.norm(d) < (self.tol if self.calls_in_phase < 15 else 2.5 * self.tol)
        if close and not moving and abs(eef[2] - self.carry_z) < 0.03:
            self._goto("lower")
            return self._lower(obs, objects)
        target = np.array([eef[0] + d[0], eef[1] + d[1], self.carry_z])
        # a bowl held by its rim swings about the fingers' axis: go gently across that axis
        yaw = self.candidates[self.cand][0]
        axis = np.array([-np.sin(yaw), np.cos(yaw)])
        across = abs(float(np.dot(d, [-axis[1], axis[0]]))) / (np.linalg.norm(d) + 1e-9)
        speed = 1.0 - 0.5 * across if self._rim() else 1.0
        return self._action(obs, target, CLOSE, speed=speed)

    def _place_height(self, obs, objects) -> float:
        """eef z that puts A's bottom where it is released."""
        pred, a, b = self.task
        ga, gb = geometry(a), geometry(b)
        a_bottom = objects[a]["pos"][2] + ga[0]
        if pred == "on":
            want = objects[b]["pos"][2] + gb[1] + 0.012
        else:  # inside a container: half way down its walls
            want = objects[b]["pos"][2] + gb[0] + 0.5 * (gb[1] - gb[0])
        return obs["eef_pos"][2] + (want - a_bottom)

    def _lower(self, obs, objects):
        _, a, b = self.task
        eef = obs["eef_pos"]
        if not self._holding(obs, objects):
            self._goto("release")
            return self._release(obs, objects)
        z = self._place_height(obs, objects)
        d = np.array(objects[b]["pos"][:2]) - np.array(objects[a]["pos"][:2])
        stalled = self._stalled(eef[2]) and self.calls_in_phase > 1
        low = eef[2] - z < 0.008 or stalled
        if (low and np.linalg.norm(d) < 1.5 * self.tol) or self.calls_in_phase > 12:
            self._goto("release")
            return self._release(obs, objects)
        return self._action(obs, [eef[0] + d[0], eef[1] + d[1], z], CLOSE, speed=0.7)

    def _release(self, obs, objects):
        if self.calls_in_phase > 2:
            self._goto("retreat")
            return self._retreat(obs, objects)
        return self._action(obs, obs["eef_pos"], OPEN)

    def _retreat(self, obs, objects):
        if self.calls_in_phase > 4:
            self._goto("done")
        return self._action(obs, obs["eef_pos"] + [0, 0, 0.06], OPEN, speed=0.5)
