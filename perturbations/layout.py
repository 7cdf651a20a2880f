"""Layout: the movable objects are displaced on the table after the init state, then settled;
and/or distractor objects from LIBERO's own object pool are added (``distractors=N``, 1-5).

Shift (``level`` or ``shift``): every free-jointed object (LIBERO's movable objects; fixtures such
as cabinets and stoves stay) is moved horizontally in a random direction by
``mean_shift * U(0.5, 1.5)``, so the mean displacement is ``mean_shift``: by level 2.9 / 3.95 /
5.0 / 6.05 / 7.1 cm, the 2.9-7.1 cm range of LIBERO-Plus's ``_levelL_sampleS`` variants (docs/protocol.md)
spaced evenly (their BDDLs move region centres by 3.1 / 4.1 / 5.1 / 6.1 / 7.3 cm on average, about
1 cm a level); or ``shift`` metres given explicitly. A draw that makes any moved object penetrate another body (beyond
what the init state already had) is redrawn, up to 30 times, then the shifts are halved until it is
collision-free. The scene is then settled (400 physics steps of 2 ms with the arm held, clock
restored) before the first observation, so objects rest where they land. Without ``distractors``
the level defaults to 3; ``distractors=N`` alone adds objects and shifts nothing.

Distractors (the only case that rebuilds the scene, ``rebuilds_scene``): N categories are drawn,
without replacement, from ``POOL`` (LIBERO's grocery objects, each checked to build from the
installed asset wheels), leaving out categories the task already has, so a distractor is never a
twin of a task object. ``scene()`` writes the base BDDL plus those objects (each ``On`` its own
parking spot 1.5 m off the workspace, where LIBERO's reset sampler cannot collide with the task's
objects) to a content-hashed file under ``$XDG_CACHE_HOME/libero-bench/bddl/``; the objects are
listed in sorted order, so every episode that draws the same set reuses one built scene. The
language, ``obj_of_interest`` and the goal are unchanged. After LIBERO's reset, ``init_state`` maps
the task's init state onto the longer state vector by joint name (the added free joints keep their
parked values), so the task's objects are exactly where LIBERO puts them. ``after_reset`` then puts
each distractor upright with a random yaw at a random spot within 10 cm of the task objects'
bounding box (grown to at least 50 x 60 cm around its centre): its footprint (the world box of
its geoms) must clear every object's and fixture's by 1 cm, five downward rays (centre and
corners) must all hit the bare table or floor within 4 mm of one height, and it must not
penetrate anything, else it is redrawn (up to 400 times; then the episode is an infra error).
Distractors are dropped from 2 mm and settled with everything else held (when nothing is shifted),
so the task's objects, fixtures and arm stay bit-identical to the clean scene's. The realised
``added`` list (name, category, position after settling, yaw) is filled in by ``scene()`` and
``after_reset``; the worker records it in the row's ``variant``.

``sample`` is pure, so it draws a seed; the per-object shifts, the distractor categories and
their placement are functions of that seed and the scene (object names sorted), the same on any
machine. Not upstream's objects: LIBERO-Plus's 13 distractor kinds live in its ``assets.zip``, so
its ``_add_N`` variants run with these (same count) as ``fidelity=substitute``.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np

from bench.core.errors import BenchError, EpisodeError
from perturbations._util import get_float, get_int, get_level, name_of, qaxis, qmul
from perturbations.base import Perturbation

MEAN_SHIFT = (0.029, 0.0395, 0.050, 0.0605, 0.071)  # metres, by level
SETTLE_STEPS = 400
TOL = 2e-3  # metres of penetration that count as a collision
#: LIBERO's small graspable grocery objects (hope_objects), every one built and settled in a test
POOL = ("alphabet_soup", "bbq_sauce", "butter", "chocolate_pudding", "cookies", "cream_cheese",
        "ketchup", "macaroni_and_cheese", "milk", "orange_juice", "popcorn", "salad_dressing",
        "tomato_sauce")
PARK = (1.5, -0.5, 0.25)  # parking spots (x, y0, dy) from the workspace centre, off the table
CLEAR = 0.01  # metres of footprint clearance around every object and fixture
NEAR = 0.10  # distractors go within this distance of the task objects' bounding box ...
MIN_HALF = (0.25, 0.30)  # ... which is grown to at least this half-size (x, y) in metres
DROP = 0.002  # metres above the support a distractor is released from
PLACE_TRIES = 400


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


def _subtree_geoms(model, root: int) -> np.ndarray:
    return np.flatnonzero(model.body_rootid[model.geom_bodyid] == root)


def footprint(model, data, root: int) -> np.ndarray:
    """World box (xmin, ymin, zmin, xmax, ymax, zmax) of every geom of a root body's subtree."""
    lo, hi = np.full(3, np.inf), np.full(3, -np.inf)
    corners = np.array([[sx, sy, sz] for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)])
    for g in _subtree_geoms(model, root):
        c, h = model.geom_aabb[g, :3], model.geom_aabb[g, 3:]
        pts = data.geom_xpos[g] + (c + corners * h) @ data.geom_xmat[g].reshape(3, 3).T
        lo, hi = np.minimum(lo, pts.min(0)), np.maximum(hi, pts.max(0))
    return np.r_[lo, hi]


def _overlaps(a, b, clear: float) -> bool:
    return bool(a[0] < b[3] + clear and b[0] < a[3] + clear and
                a[1] < b[4] + clear and b[1] < a[4] + clear)


class LayoutPerturbation(Perturbation):
    """Object placement shifts (levels by mean displacement) and added distractor objects,
    collision-free and settled."""

    name = "layout"
    dimension = "layout"
    params_schema = {"level": int, "shift": float, "distractors": int}

    def __init__(self, **params):
        super().__init__(**params)
        self._n = get_int(self, params, "distractors", 0, 5, default=0)
        self._shift = get_float(self, params, "shift", 0.0, 0.3)
        default = None if self._shift is not None or self._n else 3
        self._level = get_level(self, params, default=default)
        self.rebuilds_scene = self._n > 0

    def sample(self, rng: np.random.Generator) -> dict:
        mean = self._shift if self._shift is not None else (
            MEAN_SHIFT[self._level - 1] if self._level else 0.0)
        out = {"level": self._level, "mean_shift": mean, "seed": int(rng.integers(2**31))}
        if self._n:
            out["distractors"] = self._n
        return out

    @staticmethod
    def shifts(names: list[str], realised: dict, attempt: int) -> np.ndarray:
        """[n, 2] displacements of the named objects for one attempt (pure)."""
        rng = np.random.default_rng([realised["seed"], attempt])
        ang = rng.uniform(0, 2 * math.pi, len(names))
        mag = realised["mean_shift"] * rng.uniform(0.5, 1.5, len(names))
        return np.stack([np.cos(ang) * mag, np.sin(ang) * mag], axis=1)

    # --- distractors: the rebuilt scene ---------------------------------------------------
    @staticmethod
    def choose(base_bddl: str, realised: dict) -> list[dict]:
        """The distractors (name, category) for a base scene: pure, sorted by category."""
        from perturbations._bddl import scene_objects

        info = scene_objects(Path(base_bddl).read_text(encoding="utf-8"))
        present = {c for _, c in info["objects"]}
        taken = {n for n, _ in info["objects"] + info["fixtures"]}
        order = np.random.default_rng([realised["seed"], 1]).permutation(len(POOL))
        cats = [POOL[i] for i in order if POOL[i] not in present][: realised["distractors"]]
        if len(cats) < realised["distractors"]:
            raise BenchError(f"layout: only {len(cats)} of LIBERO's {len(POOL)} pool objects are "
                             f"not already in {Path(base_bddl).name}; use distractors<={len(cats)}")
        out = []
        for c in sorted(cats):
            k = 1
            while f"{c}_{k}" in taken:
                k += 1
            out.append({"name": f"{c}_{k}", "category": c})
        return out

    def scene(self, base_bddl: str, realised: dict) -> str | None:
        """Write (or reuse) the BDDL with the distractors; records them in ``realised``."""
        from perturbations._bddl import with_objects, write_cached

        if not realised.get("distractors"):
            return None
        added = self.choose(base_bddl, realised)
        realised["added"] = added
        x, y0, dy = PARK
        objects = [(a["name"], a["category"]) for a in added]
        text = with_objects(Path(base_bddl).read_text(encoding="utf-8"), objects,
                            [(x, y0 + dy * i) for i in range(len(added))])
        return write_cached(text, Path(base_bddl).stem[:60] + "_distractors")

    @staticmethod
    def _added_roots(env, realised: dict) -> list[int]:
        if realised.get("distractors") and "added" not in realised:
            raise EpisodeError("reset", "layout: distractors need the scene that scene() writes; "
                               f"this env was built from {env.bddl_file}")
        ids = env.robosuite_env.obj_body_id
        try:
            return [int(env.model.body_rootid[ids[a["name"]]]) for a in realised.get("added", ())]
        except KeyError as e:
            raise EpisodeError("reset", f"layout: distractor {e} is not in the built scene "
                               f"{env.bddl_file}") from None

    def _keep(self, env, realised: dict) -> tuple[np.ndarray, np.ndarray]:
        """qpos and qvel masks of everything but the distractors (the base scene's state)."""
        m = env.model
        roots = set(self._added_roots(env, realised))
        keep_q, keep_v = np.ones(m.nq, bool), np.ones(m.nv, bool)
        for j in range(m.njnt):
            if int(m.body_rootid[m.jnt_bodyid[j]]) in roots:
                nq, nv = {0: (7, 6), 1: (4, 3)}.get(int(m.jnt_type[j]), (1, 1))
                keep_q[m.jnt_qposadr[j]:m.jnt_qposadr[j] + nq] = False
                keep_v[m.jnt_dofadr[j]:m.jnt_dofadr[j] + nv] = False
        return keep_q, keep_v

    def init_state(self, env, state: np.ndarray, realised: dict) -> np.ndarray:
        """Map the task's init state onto the scene with distractors, by joint name: the added
        free joints keep their parked values, everything else comes from ``state``."""
        m = env.model
        self._added_roots(env, realised)
        if not realised.get("added") or state.size == 1 + m.nq + m.nv:
            return state
        keep_q, keep_v = self._keep(env, realised)
        kq, kv = int(keep_q.sum()), int(keep_v.sum())
        if state.size != 1 + kq + kv:
            raise EpisodeError("reset", f"layout: the init state has {state.size} values; the "
                               f"scene without its distractors needs {1 + kq + kv}")
        qpos, qvel = env.data.qpos.copy(), np.zeros(m.nv)
        qpos[keep_q] = state[1:1 + kq]
        qvel[keep_v] = state[1 + kq:]
        return np.r_[state[0], qpos, qvel]

    # --- hooks -----------------------------------------------------------------------------
    def after_reset(self, env, realised: dict) -> None:
        import mujoco

        m, d = env.model, env.data
        droots = set(self._added_roots(env, realised))
        objs = [o for o in movable_objects(m) if int(m.body_rootid[o[2]]) not in droots]
        shifted = bool(objs) and realised["mean_shift"] > 0
        if shifted:
            self._shift_objects(env, realised, objs)
        if droots:
            self._place(env, realised, objs)
        if shifted:
            self._settle(env)
        elif droots:  # only the distractors move: the rest stays exactly as LIBERO put it
            keep_q, keep_v = self._keep(env, realised)
            self._settle(env, np.flatnonzero(keep_q), np.flatnonzero(keep_v))
        if droots:
            for a, r in zip(realised["added"], self._added_roots(env, realised)):
                a["pos"] = [round(float(v), 4) for v in d.xpos[r]]
        mujoco.mj_forward(m, d)

    def _shift_objects(self, env, realised: dict, objs) -> None:
        import mujoco

        m, d = env.model, env.data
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

    def _place(self, env, realised: dict, objs) -> None:
        """Put each distractor upright, collision-free, on the bare workspace near the objects."""
        import mujoco

        m, d = env.model, env.data
        mujoco.mj_forward(m, d)
        droots = self._added_roots(env, realised)
        others = {int(m.body_rootid[b]) for b in env.robosuite_env.obj_body_id.values()}
        blocked = {int(m.body_rootid[b]) for b in range(m.nbody)
                   if name_of(m, "body", b).startswith(("robot0_", "gripper0_", "mount0_"))}
        blocked |= others
        boxes = [footprint(m, d, r) for r in sorted(others - set(droots))]
        if objs:
            centres = np.array([d.xpos[b][:2] for _, _, b in objs])
            mid, half = (centres.min(0) + centres.max(0)) / 2, np.ptp(centres, 0) / 2 + NEAR
        else:
            mid, half = np.asarray(env.robosuite_env.workspace_offset, float)[:2], np.zeros(2)
        half = np.maximum(half, MIN_HALF)
        lo, hi = mid - half, mid + half
        rng = np.random.default_rng([realised["seed"], 2])
        geomid = np.zeros(1, np.int32)
        for a, root in zip(realised["added"], droots):
            jnt = m.body_jntadr[root]
            adr = m.jnt_qposadr[jnt]
            q0 = d.qpos[adr + 3:adr + 7].copy()  # LIBERO's upright orientation for this object
            park = d.qpos[adr:adr + 3].copy()
            for _ in range(PLACE_TRIES):
                x, y = rng.uniform(lo, hi)
                yaw = float(rng.uniform(0, 360))
                d.qpos[adr:adr + 3] = park
                d.qpos[adr + 3:adr + 7] = qmul(qaxis((0, 0, 1), yaw), q0)
                mujoco.mj_kinematics(m, d)
                box = footprint(m, d, root) - np.r_[park, park]
                box[[0, 3]] += x
                box[[1, 4]] += y
                if any(_overlaps(box, b, CLEAR) for b in boxes):
                    continue
                tops = []
                for px, py in ((x, y), *((box[i], box[j]) for i in (0, 3) for j in (1, 4))):
                    px, py = px + 0.1 * (x - px), py + 0.1 * (y - py)
                    dist = mujoco.mj_ray(m, d, np.array([px, py, park[2] + 1.0]),
                                         np.array([0.0, 0.0, -1.0]), None, 1, -1, geomid)
                    hit = int(m.body_rootid[m.geom_bodyid[geomid[0]]]) if geomid[0] >= 0 else -1
                    if dist < 0 or hit in blocked:
                        break
                    tops.append(park[2] + 1.0 - dist)
                if len(tops) < 5 or max(tops) - min(tops) > 0.004:
                    continue
                z = max(tops) + DROP - box[2]
                d.qpos[adr:adr + 3] = (x, y, z)
                mujoco.mj_forward(m, d)
                if _penetrations(m, d, {root}) == 0:
                    break
            else:
                d.qpos[adr:adr + 3] = park
                raise EpisodeError("reset", f"layout: found no collision-free place for "
                                   f"distractor {a['name']} in {PLACE_TRIES} tries")
            a["yaw"] = round(yaw, 1)
            boxes.append(footprint(m, d, root))

    @staticmethod
    def _settle(env, hold_q=None, hold_v=None) -> None:
        """Step the physics with the arm (and the ``hold_q``/``hold_v`` entries) held; the clock
        is restored."""
        import mujoco

        m, d = env.model, env.data
        robot = env.robosuite_env.robots[0]
        qi = np.r_[robot._ref_joint_pos_indexes, robot._ref_gripper_joint_pos_indexes]
        vi = np.r_[robot._ref_joint_vel_indexes, robot._ref_gripper_joint_vel_indexes]
        extra_q = np.zeros(0, int) if hold_q is None else np.asarray(hold_q, int)
        extra_v = np.zeros(0, int) if hold_v is None else np.asarray(hold_v, int)
        keep_q, keep_v = d.qpos[extra_q].copy(), d.qvel[extra_v].copy()
        hold, t0 = d.qpos[qi].copy(), d.time
        d.qvel[:] = 0
        for _ in range(SETTLE_STEPS):
            mujoco.mj_step(m, d)
            d.qpos[qi] = hold
            d.qvel[vi] = 0
            d.qpos[extra_q] = keep_q
            d.qvel[extra_v] = 0
        d.qvel[extra_v] = keep_v
        d.time = t0
        mujoco.mj_forward(m, d)
