"""A faster robosuite step for LIBERO's Panda arm under OSC_POSE, bit-identical to the stock one.

robosuite's ``MujocoEnv.step`` runs 25 substeps per control step; each one calls ``mj_forward``,
then the controller, which calls ``mj_forward`` again on the same state, then ``mj_step``, which
recomputes the position and velocity stages a third time. Around that sits Python that looks
up names, rebuilds limits and re-checks dimensions on every substep. ``FastStepper.step`` runs
the same control flow with the same floating-point operations in the same order and drops only
work whose result is already in ``mjData``:

- the controller's second ``mj_forward`` becomes ``mj_forwardSkip(mjSTAGE_VEL)``. qpos and qvel
  have not changed since the substep's first forward, so the position and velocity stages
  would reproduce the same values. The acceleration stage still runs, because it moves
  ``qacc_warmstart``, which the next solve starts from.
- ``mj_step`` becomes ``mj_checkPos``, ``mj_checkVel``, then ``mj_step2`` (acceleration stage
  plus integration) for the same reason. The stock ``mj_step`` runs again if a check reset the
  data.
- on the non-policy substeps, the OSC controller's update and torque computation run here with
  cached indices. They call robosuite's own ``opspace_matrices``, ``orientation_error`` and
  ``nullspace_torques``, and the gripper's own ``format_action``. The first substep of every
  control step (goal setting, history buffers) runs robosuite's code unchanged.

LIBERO's success predicates ask robosuite's ``check_contact`` up to twice per control step, and
it loops over the contacts in Python; ``ContactCheck`` gives the same answer from per-geom masks.

Observables are updated by robosuite's own code on every substep, as in the stock loop. The
``on_sample`` hook fires right after the substep at which they sample. That is where a camera
observable would render: after the 23rd of the 25 substeps, where upstream's do after its
``reset()`` + ``set_init_state()``. ``tests/test_fast_step.py``
compares the whole ``mjData`` state bit for bit with the stock step. Configurations other than
one single-arm robot with a fixed-impedance, uncoupled, uninterpolated OSC_POSE controller fall
back to the stock control code inside the same loop (``FastStepper.reason`` says why).
"""

from __future__ import annotations

from typing import Callable

import mujoco
import numpy as np
from robosuite.models.base import MujocoModel
from robosuite.utils.control_utils import nullspace_torques, opspace_matrices, orientation_error

_BADQPOS, _BADQVEL = mujoco.mjtWarning.mjWARN_BADQPOS, mujoco.mjtWarning.mjWARN_BADQVEL


def unsupported_reason(env) -> str | None:
    """Why the fast controller path cannot be used for this robosuite env (None if it can)."""
    from robosuite.controllers.osc import OperationalSpaceController
    from robosuite.robots.single_arm import SingleArm

    if len(env.robots) != 1 or type(env.robots[0]) is not SingleArm:
        return "not one single-arm robot"
    r = env.robots[0]
    c = r.controller
    if type(c) is not OperationalSpaceController or not c.use_ori:
        return f"controller {type(c).__name__} is not OSC_POSE"
    if c.impedance_mode != "fixed" or not c.uncoupling:
        return "OSC impedance mode is not fixed/uncoupled"
    if c.interpolator_pos is not None or c.interpolator_ori is not None:
        return "OSC uses an interpolator"
    if not r.has_gripper or r.gripper.dof != 1:
        return "gripper is not one-dof"
    if env.viewer is not None:
        return "an on-screen viewer is attached"
    return None


class ContactCheck:
    """``MujocoEnv.check_contact`` without its Python loop over contacts: the same answer.

    robosuite tests, for each active contact, whether each geom's name is in each group. That
    membership is evaluated here once per geom id and group (cached per compiled model), and the
    contacts' geom pairs are looked up in those masks with numpy. LIBERO's success predicates call
    this up to twice per control step (the reward and the done check), at 0.2-0.4 ms each in
    robosuite's Python (``benchmarks/contact_check.py``)."""

    def __init__(self, env):
        self.env = env
        self._model = None
        self._masks: dict = {}

    def _mask(self, geoms) -> np.ndarray:
        key = tuple(geoms)
        mask = self._masks.get(key)
        if mask is None:
            m = self.env.sim.model
            mask = np.array([m.geom_id2name(i) in geoms for i in range(m.ngeom)], dtype=bool)
            self._masks[key] = mask
        return mask

    def __call__(self, geoms_1, geoms_2=None) -> bool:
        # the same argument handling as robosuite's check_contact
        if type(geoms_1) is str:
            geoms_1 = [geoms_1]
        elif isinstance(geoms_1, MujocoModel):
            geoms_1 = geoms_1.contact_geoms
        if type(geoms_2) is str:
            geoms_2 = [geoms_2]
        elif isinstance(geoms_2, MujocoModel):
            geoms_2 = geoms_2.contact_geoms
        d = self.env.sim.data._data
        if d.ncon == 0:
            return False
        if self.env.sim.model._model is not self._model:  # a hard reset compiled a new model
            self._model, self._masks = self.env.sim.model._model, {}
        c = d.contact
        g1, g2 = c.geom1[: d.ncon], c.geom2[: d.ncon]
        a = self._mask(geoms_1)
        if geoms_2 is None:
            return bool(np.any(a[g1] | a[g2]))
        b = self._mask(geoms_2)
        return bool(np.any((a[g1] & b[g2]) | (b[g1] & a[g2])))


class FastStepper:
    """Steps one robosuite env (the LIBERO problem instance, ``OffScreenRenderEnv.env``)."""

    def __init__(self, env, fast: bool = True):
        from libero.libero.envs.bddl_base_domain import BDDLBaseDomain
        from robosuite.environments.base import MujocoEnv

        # step() replays BDDLBaseDomain.step over MujocoEnv.step; a class that changes either
        # would be silently bypassed, so it is refused instead
        for name, owner in (("step", BDDLBaseDomain), ("_post_action", BDDLBaseDomain),
                            ("_get_observations", MujocoEnv), ("_update_observables", MujocoEnv)):
            if getattr(type(env), name, None) is not getattr(owner, name):
                raise NotImplementedError(f"{type(env).__name__} overrides {name}; bench.fast_step "
                                          f"only replays {owner.__name__}.{name}")
        self.env = env
        self.reason = unsupported_reason(env) if fast else "disabled (fast=False)"
        # the success predicates' contact test, replaced on this instance only (same answers,
        # tests/test_fast_step.py::test_contact_check_answers_as_robosuite)
        if self.reason is None and not isinstance(env.__dict__.get("check_contact"), ContactCheck):
            env.check_contact = ContactCheck(env)
        self._bound = None  # the controller object the caches below belong to

    def _bind(self, robot) -> None:
        """Cache indices for the current robot/controller (robosuite rebuilds the controller on
        every reset, and the robot on a hard reset)."""
        m = self.env.sim.model
        c = robot.controller
        self._robot, self._bound = robot, c
        self._sid = m.site_name2id(c.eef_name)
        self._qvi = np.asarray(c.qvel_index)
        self._arm_idx = np.asarray(robot._ref_joint_actuator_indexes)
        self._grip_idx = [m.actuator_name2id(a) for a in robot.gripper.actuators]
        rng = m.actuator_ctrlrange[self._grip_idx]
        self._grip_bias = 0.5 * (rng[:, 1] + rng[:, 0])
        self._grip_weight = 0.5 * (rng[:, 1] - rng[:, 0])
        self._torque_low, self._torque_high = robot.torque_limits
        self._arm_dim = c.control_dim

    def step(self, action, on_sample: Callable[[], None] | None = None):
        """``env.step(action)`` with LIBERO's wrapper semantics: returns (obs, reward, done, info),
        ``done`` being the BDDL success check."""
        e = self.env
        if e.action_dim == 4 and len(action) > 4:  # LIBERO's OSC_POSITION conversion
            action = np.concatenate((np.array(action)[:3], np.array(action)[-1:]), axis=-1)
        if e.done:
            raise ValueError("executing action in terminated episode")
        e.timestep += 1
        m, d = e.sim.model._model, e.sim.data._data
        fast = self.reason is None
        if fast and e.robots[0].controller is not self._bound:
            self._bind(e.robots[0])
        step2 = fast and m.opt.integrator != mujoco.mjtIntegrator.mjINT_RK4
        nv = m.nv
        cache = e._obs_cache
        ref = next(iter(e._observables))  # all observables sample on the same substep
        policy_step = True
        for _ in range(int(e.control_timestep / e.model_timestep)):
            mujoco.mj_forward(m, d)
            if policy_step or not fast:
                e._pre_action(action, policy_step)
            else:
                self._control(action, m, d, nv)
            if step2:
                w = d.warning[_BADQPOS].number + d.warning[_BADQVEL].number
                mujoco.mj_checkPos(m, d)
                mujoco.mj_checkVel(m, d)
                if d.warning[_BADQPOS].number + d.warning[_BADQVEL].number != w:
                    mujoco.mj_step(m, d)  # the check reset the data: the stock step from here
                else:
                    mujoco.mj_step2(m, d)
            else:
                e.sim.step()
            before = cache.get(ref)
            e._update_observables()
            if on_sample is not None and cache.get(ref) is not before:
                on_sample()
            policy_step = False
        e.cur_time += e.control_timestep
        reward, _, info = e._post_action(action)
        obs = e._get_observations()
        return obs, reward, e._check_success(), info

    def _control(self, action, m, d, nv):
        """``robot.control(action, policy_step=False)`` for SingleArm + fixed OSC_POSE."""
        r, c = self._robot, self._bound
        sid, qvi = self._sid, self._qvi
        # controller.update(): its sim.forward() on an unchanged qpos/qvel, acceleration stage only
        mujoco.mj_forwardSkip(m, d, mujoco.mjtStage.mjSTAGE_VEL, 0)
        c.ee_pos = np.array(d.site_xpos[sid])
        c.ee_ori_mat = np.array(d.site_xmat[sid].reshape([3, 3]))
        jacp = np.zeros((3, nv))
        jacr = np.zeros((3, nv))
        mujoco.mj_jacSite(m, d, jacp, jacr, sid)
        c.ee_pos_vel = np.dot(jacp, d.qvel)
        c.ee_ori_vel = np.dot(jacr, d.qvel)
        c.joint_pos = np.array(d.qpos[c.qpos_index])
        c.joint_vel = np.array(d.qvel[c.qvel_index])
        c.J_pos = jacp[:, qvi]
        c.J_ori = jacr[:, qvi]
        c.J_full = np.vstack([c.J_pos, c.J_ori])
        full = np.ndarray(shape=(nv, nv), dtype=np.float64, order="C")
        mujoco.mj_fullM(m, full, d.qM)
        c.mass_matrix = full[qvi, :][:, qvi]
        # controller.run_controller(), fixed impedance, no interpolators, uncoupled pos/ori
        ori_error = orientation_error(np.array(c.goal_ori), c.ee_ori_mat)
        desired_force = np.multiply(np.array(c.goal_pos) - c.ee_pos, np.array(c.kp[0:3])) + \
            np.multiply(-c.ee_pos_vel, c.kd[0:3])
        desired_torque = np.multiply(ori_error, np.array(c.kp[3:6])) + \
            np.multiply(-c.ee_ori_vel, c.kd[3:6])
        lambda_full, lambda_pos, lambda_ori, nullspace_matrix = opspace_matrices(
            c.mass_matrix, c.J_full, c.J_pos, c.J_ori)
        wrench = np.concatenate([np.dot(lambda_pos, desired_force), np.dot(lambda_ori, desired_torque)])
        torques = np.dot(c.J_full.T, wrench) + d.qfrc_bias[qvi]
        torques += nullspace_torques(c.mass_matrix, nullspace_matrix, c.initial_joint, c.joint_pos,
                                     c.joint_vel)
        c.torques = torques
        c.new_update = True
        # robot.control(): clip, gripper, actuate
        r.torques = np.clip(torques, self._torque_low, self._torque_high)
        g = r.gripper.format_action(action[self._arm_dim:])
        d.ctrl[self._grip_idx] = self._grip_bias + self._grip_weight * g
        d.ctrl[self._arm_idx] = r.torques
