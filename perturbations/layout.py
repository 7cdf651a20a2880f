"""Layout: the movable objects are displaced on the table after the init state, then settled.

Every free-jointed object (LIBERO's movable objects; fixtures such as cabinets and stoves stay) is
moved horizontally in a random direction by ``mean_shift * U(0.5, 1.5)``, so the mean
displacement is ``mean_shift``: by level 1.2 / 2.3 / 3.3 / 4.4 / 5.5 cm, the mean region-centre
shifts of LIBERO-Plus's ``_levelL_sampleS`` variants; or ``shift`` metres given explicitly.
A draw that makes any moved object penetrate another body (beyond what the init state already
had) is redrawn, up to 30 times, then the shifts are halved until it is collision-free. The scene
is then settled (400 physics steps of 2 ms with the arm held, clock restored) before the first
observation, so objects rest where they land.

``sample`` is pure, so it draws a seed; the per-object shifts are a function of that seed and the
scene's object names (sorted), the same on any machine.

Not done yet: added distractor objects. LIBERO-Plus's 13 distractor kinds live in its
``assets.zip``; drawing from LIBERO's own object pool needs a BDDL edit and a scene rebuild
(``rebuilds_scene``), left as a follow-up.
"""

from __future__ import annotations

import math

import numpy as np

from perturbations._util import get_float, get_level, name_of
from perturbations.base import Perturbation

MEAN_SHIFT = (0.012, 0.023, 0.033, 0.044, 0.055)  # metres, by level
SETTLE_STEPS = 400
TOL = 2e-3  # metres of penetration that count as a collision


def movable_objects(model) -> list[tuple[str, int, int]]:
    """(name, qpos address, body id) of every free-jointed non-robot body, sorted by name."""
    out = []
    for j in range(model.njnt):
        if model.jnt_type[j] == 0:  # mjJNT_FREE
            b = int(model.jnt_bodyid[j])
            name = name_of(model, "body", b)
            if not name.startswith(("robot0_", "gripper0_", "mount0_")):
                out.append((name, int(model.jnt_qposadr[j]), b))
    return sorted(out)


def _penetrations(model, data, bodies: set[int]) -> int:
    """Contacts deeper than TOL that involve one of ``bodies`` (counted by root body pair)."""
    n = 0
    for i in range(data.ncon):
        c = data.contact[i]
        b1 = int(model.body_rootid[model.geom_bodyid[c.geom1]])
        b2 = int(model.body_rootid[model.geom_bodyid[c.geom2]])
        if c.dist < -TOL and (b1 in bodies or b2 in bodies) and b1 != b2:
            n += 1
    return n


class LayoutPerturbation(Perturbation):
    """Object placement shifts (levels by mean displacement), collision-free and settled."""

    name = "layout"
    dimension = "layout"
    params_schema = {"level": int, "shift": float}

    def __init__(self, **params):
        super().__init__(**params)
        self._shift = get_float(self, params, "shift", 0.0, 0.3)
        self._level = get_level(self, params, default=None if self._shift is not None else 3)

    def sample(self, rng: np.random.Generator) -> dict:
        mean = self._shift if self._shift is not None else MEAN_SHIFT[self._level - 1]
        return {"level": self._level, "mean_shift": mean, "seed": int(rng.integers(2**31))}

    @staticmethod
    def shifts(names: list[str], realised: dict, attempt: int) -> np.ndarray:
        """[n, 2] displacements of the named objects for one attempt (pure)."""
        rng = np.random.default_rng([realised["seed"], attempt])
        ang = rng.uniform(0, 2 * math.pi, len(names))
        mag = realised["mean_shift"] * rng.uniform(0.5, 1.5, len(names))
        return np.stack([np.cos(ang) * mag, np.sin(ang) * mag], axis=1)

    def after_reset(self, env, realised: dict) -> None:
        import mujoco

        m, d = env.model, env.data
        objs = movable_objects(m)
        if not objs or realised["mean_shift"] <= 0:
            return
        adr = np.array([a for _, a, _ in objs])
        bodies = {int(m.body_rootid[b]) for _, _, b in objs}
        base = d.qpos[adr[:, None] + np.arange(2)].copy()
        mujoco.mj_forward(m, d)
        allowed = _penetrations(m, d, bodies)

        def place(delta) -> bool:
            d.qpos[adr[:, None] + np.arange(2)] = base + delta
            mujoco.mj_forward(m, d)
            return _penetrations(m, d, bodies) <= allowed

        names = [n for n, _, _ in objs]
        for attempt in range(30):
            delta = self.shifts(names, realised, attempt)
            if place(delta):
                break
        else:
            delta = self.shifts(names, realised, 0)
            while not place(delta) and np.abs(delta).max() > 1e-4:
                delta = delta / 2
        self._settle(env)

    @staticmethod
    def _settle(env) -> None:
        import mujoco

        m, d = env.model, env.data
        robot = env.robosuite_env.robots[0]
        qi = np.r_[robot._ref_joint_pos_indexes, robot._ref_gripper_joint_pos_indexes]
        vi = np.r_[robot._ref_joint_vel_indexes, robot._ref_gripper_joint_vel_indexes]
        hold, t0 = d.qpos[qi].copy(), d.time
        d.qvel[:] = 0
        for _ in range(SETTLE_STEPS):
            mujoco.mj_step(m, d)
            d.qpos[qi] = hold
            d.qvel[vi] = 0
        d.time = t0
        mujoco.mj_forward(m, d)
