"""Robot: perturbed initial joints ``q0 + r*u`` and, optionally, a recoloured robot.

Joint perturbation. ``u`` is a unit Gaussian direction in the 7-D joint space and ``r`` the radius:
``level`` L gives r = 0.1*L rad with u from the episode generator; ``index`` K (1-500) gives
LIBERO-Plus's own vector K, regenerated exactly as its one-off generator did (``np.random.seed(42)``,
one ``randn(7)`` per K in order, r = 0.1*ceil(K/100), rounded to 8 decimals).

Modes:
- ``liberoplus`` (default): the vector becomes the robot's ``init_qpos`` before reset, so the
  controller is built around it (OSC nullspace target ``initial_joint``), and then the init state
  puts the arm back at its stored pose. The perturbation survives only in the controller's target
  and the arm drifts towards it during the wait steps, exactly as in LIBERO-Plus.
- ``start``: after the init state the arm joints are set to the vector and the controller's
  targets follow, so the arm really starts there. If that pose penetrates anything but the robot
  itself, it is pulled back along the same direction (bisection) to the farthest collision-free
  fraction, so the realised ``qpos`` is where the arm was aimed, not always where it lands.

Appearance (``appearance=true`` for random colours, or a colour ``red`` / ``0.8/0.1/0.1``):
the robot's link materials and its gripper geoms are recoloured (light parts take the colour,
dark parts a darker shade), visual only. With only ``appearance`` given, physics is untouched.
"""

from __future__ import annotations

import functools
import math

import numpy as np

from perturbations._util import fail, get_choice, get_int, get_level, name_of, number_list
from perturbations.base import Perturbation

# LIBERO's MountedPanda / OnTheGroundPanda init_qpos, the q0 of LIBERO-Plus's generator.
Q0 = np.array([0.0, -1.61037389e-01, 0.00, -2.44459747e00, 0.00, 2.22675220e00, np.pi / 4])
RADII = (0.1, 0.2, 0.3, 0.4, 0.5)
MODES = ("liberoplus", "start")
COLOURS = {"red": (0.8, 0.1, 0.1), "green": (0.1, 0.6, 0.2), "blue": (0.1, 0.3, 0.8),
           "yellow": (0.9, 0.8, 0.1), "orange": (0.95, 0.5, 0.1), "purple": (0.5, 0.2, 0.7),
           "black": (0.05, 0.05, 0.05), "white": (0.95, 0.95, 0.95), "pink": (0.95, 0.5, 0.7),
           "cyan": (0.1, 0.8, 0.8), "gray": (0.5, 0.5, 0.5)}


@functools.lru_cache(maxsize=1)
def upstream_vectors() -> np.ndarray:
    """LIBERO-Plus's 500 perturbed initial joint vectors, [500, 7]; row K-1 is vector K."""
    rs = np.random.RandomState(42)
    out = np.empty((500, 7))
    for k in range(500):
        u = rs.randn(7)
        out[k] = np.round(Q0 + u / np.linalg.norm(u) * RADII[k // 100], 8)
    return out


def robot_geoms(model) -> list[int]:
    """Visual geoms of the arm and gripper (not the mount)."""
    out = []
    for g in range(model.ngeom):
        body = name_of(model, "body", int(model.geom_bodyid[g]))
        if body.startswith(("robot0_", "gripper0_")) and model.geom_group[g] == 1:
            out.append(g)
    return out


def _bodies_of_robot(model) -> np.ndarray:
    names = [name_of(model, "body", b) for b in range(model.nbody)]
    return np.array([n.startswith(("robot0_", "gripper0_", "mount0_")) for n in names])


def penetrates(env, tol: float = 1e-3) -> bool:
    """True if a robot geom penetrates a non-robot geom by more than ``tol`` metres."""
    m, d = env.model, env.data
    is_robot = _bodies_of_robot(m)
    for i in range(d.ncon):
        c = d.contact[i]
        r1, r2 = is_robot[m.geom_bodyid[c.geom1]], is_robot[m.geom_bodyid[c.geom2]]
        if r1 != r2 and c.dist < -tol:
            return True
    return False


class RobotPerturbation(Perturbation):
    """Initial joint perturbation q0 + r*u (LIBERO-Plus radii and vectors) and robot colours."""

    name = "robot"
    dimension = "robot"
    params_schema = {"level": int, "index": int, "mode": str, "appearance": str}

    def __init__(self, **params):
        super().__init__(**params)
        self._index = get_int(self, params, "index", 1, 500)
        has_joint = "level" in params or self._index is not None
        self._level = get_level(self, params, default=3 if "appearance" not in params else None)
        if self._index is not None and "level" not in params:
            self._level = math.ceil(self._index / 100)
        self._joints = has_joint or "appearance" not in params
        self._mode = get_choice(self, params, "mode", MODES, "liberoplus")
        self._appearance = self._parse_appearance(params.get("appearance"))
        if not self._joints:
            self.visual_only = True

    def _parse_appearance(self, v):
        if v is None or v is False or (isinstance(v, str) and v.lower() in ("false", "no", "0")):
            return None
        if v is True or (isinstance(v, str) and v.lower() in ("true", "random", "yes", "1")):
            return "random"
        if isinstance(v, str) and v.lower() in COLOURS:
            return list(COLOURS[v.lower()])
        rgb = number_list(self, "appearance", v, 3)
        if not all(0 <= x <= 1 for x in rgb):
            fail(self, f"appearance colour components must be in [0, 1], got {v!r}; "
                       f"or one of true, {', '.join(COLOURS)}")
        return rgb

    def sample(self, rng: np.random.Generator) -> dict:
        out: dict = {"level": self._level}
        if self._joints:
            if self._index is not None:
                q, r = upstream_vectors()[self._index - 1], RADII[(self._index - 1) // 100]
                out["index"] = self._index
            else:
                u = rng.standard_normal(7)
                r = 0.1 * self._level
                q = Q0 + u / np.linalg.norm(u) * r
            out.update(mode=self._mode, radius=r, qpos=[round(float(x), 8) for x in q])
        if self._appearance is not None:
            link = (rng.uniform(0.05, 1.0, 3) if self._appearance == "random"
                    else np.array(self._appearance))
            grip = rng.uniform(0.05, 1.0, 3) if self._appearance == "random" else link * 0.6
            out["appearance"] = {"link_rgb": [round(float(x), 3) for x in link],
                                 "gripper_rgb": [round(float(x), 3) for x in grip]}
        return out

    def before_reset(self, env, realised: dict) -> None:
        if "qpos" in realised and realised.get("mode") == "liberoplus":
            # The live robot (soft reset) and its config (a hard reset rebuilds the robot from it).
            env.robosuite_env.robots[0].init_qpos = np.array(realised["qpos"])
            env.robosuite_env.robot_configs[0]["initial_qpos"] = np.array(realised["qpos"])

    def after_reset(self, env, realised: dict) -> None:
        if "qpos" in realised and realised.get("mode") == "start":
            self._start_at(env, np.array(realised["qpos"]))
        if "appearance" in realised:
            self._recolour(env, realised["appearance"])

    def _start_at(self, env, target: np.ndarray) -> None:
        import mujoco

        robot = env.robosuite_env.robots[0]
        idx = np.asarray(robot._ref_joint_pos_indexes)
        vidx = np.asarray(robot._ref_joint_vel_indexes)
        m, d = env.model, env.data
        start = d.qpos[idx].copy()

        def place(frac: float) -> bool:
            d.qpos[idx] = start + frac * (target - start)
            d.qvel[vidx] = 0.0
            mujoco.mj_forward(m, d)
            return not penetrates(env)

        if not place(1.0):
            lo, hi = 0.0, 1.0
            for _ in range(10):
                mid = (lo + hi) / 2
                lo, hi = (mid, hi) if place(mid) else (lo, mid)
            place(lo)
        robot.controller.update(force=True)
        robot.controller.update_initial_joints(d.qpos[idx].copy())

    @staticmethod
    def _recolour(env, spec: dict) -> None:
        m = env.model
        link, grip = np.array(spec["link_rgb"]), np.array(spec["gripper_rgb"])
        mats = set()
        for g in robot_geoms(m):
            is_grip = name_of(m, "body", int(m.geom_bodyid[g])).startswith("gripper0_")
            colour = grip if is_grip else link
            mat = int(m.geom_matid[g])
            if mat >= 0:
                if mat not in mats:
                    mats.add(mat)
                    light = m.mat_rgba[mat, :3].mean() > 0.5
                    m.mat_rgba[mat, :3] = colour if light else colour * 0.35
            else:
                light = m.geom_rgba[g, :3].mean() > 0.5
                m.geom_rgba[g, :3] = colour if light else colour * 0.35
