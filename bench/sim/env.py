"""The gymnasium-style wrapper around LIBERO's OffScreenRenderEnv.

Non-obvious behaviours:
- Images are rendered on demand, not on every physics step, unless ``render_every_step=True``
  (the standard loop, used as the benchmark baseline). A step that a consumer will read images
  after is asked for them (``step(action, render=True)``): they are rendered at the substep where
  robosuite's camera observables would sample (after the 23rd of the 25 substeps, as after
  upstream's reset + set_init_state), so they are the pixels the standard loop's observation
  holds. ``images()`` after a step that
  did not ask raises instead of rendering a state the standard loop never shows.
- Steps run through ``bench.fast_step.FastStepper``: robosuite's step, bit-identical, without
  its redundant forward passes and per-substep Python (``fast_step=False``: robosuite's own
  control code inside the same loop).
- MuJoCo renders upside down; images are rotated 180 degrees (``img[::-1, ::-1]``) here and
  nowhere else, which is the orientation LIBERO policies were trained on.
- Reset is robosuite's soft reset by default (``hard_reset=False``): the model and GL context are
  kept, and the model arrays perturbations may edit are restored from a snapshot taken at build
  time before every reset, so nothing leaks between episodes.
"""

from __future__ import annotations

import atexit
import gc
import math
import time
import weakref
from typing import Any, Sequence

import numpy as np

from bench.core.errors import EpisodeError
from bench.sim.render import unpin_import_frames
from bench.sim.libero import configure_libero

CAMERAS = {"agentview": "agentview", "wrist": "robot0_eye_in_hand"}
# Model fields a perturbation may edit; restored before every reset (all small arrays).
RESTORED_FIELDS = (
    "cam_pos", "cam_quat", "cam_fovy", "cam_pos0", "cam_mat0", "cam_poscom0",
    "light_pos", "light_dir", "light_diffuse", "light_specular", "light_ambient",
    "light_castshadow", "light_active", "light_attenuation", "light_cutoff", "light_exponent",
    "geom_rgba", "geom_matid", "mat_rgba", "mat_texid", "mat_emission", "mat_specular",
    "mat_shininess", "mat_reflectance", "mat_texrepeat", "body_pos", "body_quat",
    # not a perturbation's: robosuite hides a site at reset by negating its alpha, and LIBERO
    # shows a lit burner with 1 - alpha, so each reset with the stove on drifts it further
    "site_rgba",
)


_LIVE: "weakref.WeakSet[LiberoEnv]" = weakref.WeakSet()
_REGISTERED = False


def _close_all() -> None:
    for env in list(_LIVE):
        env.close()


def _close_at_exit(env: "LiberoEnv") -> None:
    """Close every env still open when the interpreter exits, while its GL display is alive:
    robosuite terminates the EGL display at exit (registered when the first scene made its
    context), and a context freed after that, by the last collection, prints an EGLError.
    Registered after that first build, so it runs before the display's termination."""
    global _REGISTERED
    if not _REGISTERED:
        atexit.register(_close_all)
        _REGISTERED = True
    _LIVE.add(env)


class LiberoEnv:
    """One LIBERO scene, reused across episodes and in-place variants.

    reset(seed=..., options={"init_state": array, "perturbations": [(p, realised), ...],
    "instruction": str}) -> (obs, info); step(action[7]) -> (obs, reward, terminated, truncated,
    info). ``obs`` holds proprio and the instruction; ``images()`` adds the camera images.
    """

    def __init__(self, bddl_file: str, image_size: int = 256, hard_reset: bool = False,
                 render_every_step: bool = False, cameras: Sequence[str] = ("agentview", "wrist"),
                 fast_step: bool = True):
        if image_size < 8 or image_size > 2048:
            raise ValueError(f"image_size must be in [8, 2048], got {image_size}")
        configure_libero()
        from libero.libero.envs import OffScreenRenderEnv

        from bench.sim.liberoplus_assets import ensure_registered

        ensure_registered(bddl_file)  # LIBERO-Plus classes a harness-written BDDL names (else no-op)

        self.bddl_file = bddl_file
        self.image_size = int(image_size)
        self.cameras = tuple(cameras)
        self.render_every_step = render_every_step
        t0 = time.perf_counter()
        self._env = OffScreenRenderEnv(
            bddl_file_name=bddl_file, camera_heights=self.image_size, camera_widths=self.image_size,
            camera_names=[CAMERAS[c] for c in self.cameras], use_camera_obs=render_every_step,
            hard_reset=hard_reset, horizon=100_000,
        )
        self.build_s = time.perf_counter() - t0
        unpin_import_frames()  # where this build was the first to import OpenGL
        _close_at_exit(self)
        self.language = self._env.language_instruction
        self._perturbations: list = []
        self._instruction = self.language
        self._snapshot()
        # robosuite's soft reset leaves the gripper's incremental action from the last episode;
        # a hard reset starts it from zero. Restoring it makes soft reset match hard reset.
        self._gripper_action0 = np.array(self._env.env.robots[0].gripper.current_action)
        # A hard reset rebuilds the robot objects from robot_configs: keep their pristine copy.
        self._robot_configs0 = [dict(c) for c in self._env.env.robot_configs]
        self._dirty_textures: set[int] = set()
        self._raw_obs: dict = {}
        self.frames_rendered = 0
        from bench.sim.fast_step import FastStepper

        # the standard loop (render_every_step) keeps robosuite's own step, camera observables and all
        self._stepper = None if render_every_step else FastStepper(self._env.env, fast=fast_step)
        self._frames: dict | None = None  # raw frames sampled during the last step
        self._frames_stale = False  # stepped without asking for frames
        self._t, self._images, self._frame_seed = 0, None, 0  # steps since reset, images() memo

    # --- model access for perturbations -------------------------------------------------
    @property
    def sim(self):
        return self._env.sim

    @property
    def model(self):
        return self._env.sim.model._model

    @property
    def data(self):
        return self._env.sim.data._data

    @property
    def robosuite_env(self):
        return self._env.env

    def _snapshot(self) -> None:
        m = self.model
        self._pristine = {f: getattr(m, f).copy() for f in RESTORED_FIELDS if hasattr(m, f)}
        self._pristine_tex: dict[int, np.ndarray] = {}

    def edit_texture(self, tex_id: int, rgb: np.ndarray) -> None:
        """Replace a texture's pixels and upload it to the render context (restored on reset)."""
        m = self.model
        adr, n = m.tex_adr[tex_id], m.tex_height[tex_id] * m.tex_width[tex_id] * m.tex_nchannel[tex_id]
        if int(tex_id) not in self._pristine_tex:  # only the edited texture, not all of tex_data
            self._pristine_tex[int(tex_id)] = m.tex_data[adr:adr + n].copy()
        m.tex_data[adr:adr + n] = np.asarray(rgb, dtype=np.uint8).reshape(-1)[:n]
        self._dirty_textures.add(int(tex_id))
        self._upload(int(tex_id))

    def _make_current(self) -> None:
        """robosuite renders into whichever GL context was made current last; with several envs
        in one process (--envs-per-worker, a rebuilt scene) that may be another env's."""
        ctx = self.sim._render_context_offscreen
        if ctx is not None:
            ctx.gl_ctx.make_current()

    def _upload(self, tex_id: int) -> None:
        import mujoco

        ctx = self.sim._render_context_offscreen
        if ctx is not None:
            self._make_current()
            mujoco.mjr_uploadTexture(self.model, ctx.con, tex_id)

    def _restore(self) -> None:
        m = self.model
        for f, v in self._pristine.items():
            getattr(m, f)[...] = v
        if self._dirty_textures:
            for t in sorted(self._dirty_textures):
                adr = m.tex_adr[t]
                m.tex_data[adr:adr + self._pristine_tex[t].size] = self._pristine_tex[t]
                self._upload(t)
            self._dirty_textures.clear()

    # --- gymnasium-style API ------------------------------------------------------------
    def reset(self, seed: int | None = None, options: dict | None = None):
        options = options or {}
        self._restore()
        self._perturbations = list(options.get("perturbations", ()))
        text = options.get("instruction") or self.language
        for p, realised in self._perturbations:
            text = p.instruction(text, realised)
        self._instruction = text
        robot = self._env.env.robots[0]
        robot.init_qpos = np.array(robot.robot_model.init_qpos)
        for cfg, cfg0 in zip(self._env.env.robot_configs, self._robot_configs0):
            cfg.clear()
            cfg.update(cfg0)
        robot.gripper.current_action = self._gripper_action0.copy()
        for p, realised in self._perturbations:
            p.before_reset(self, realised)
        if seed is not None:
            np.random.seed(seed % 2**32)
            self._env.seed(seed)
        self._env.reset()
        self._place_fixtures(options.get("fixture_seed", seed))
        if options.get("init_state") is not None:
            state = np.asarray(options["init_state"])
            for p, realised in self._perturbations:
                state = p.init_state(self, state, realised)
            m = self.model
            if state.size != 1 + m.nq + m.nv:
                raise EpisodeError("reset", f"the init state has {state.size} values; this scene "
                                   f"needs {1 + m.nq + m.nv} (time, qpos, qvel)")
            self._env.set_init_state(state)
        for p, realised in self._perturbations:
            p.after_reset(self, realised)
        self.sim.forward()
        # Observe the state the hooks left, without moving the observables' clocks: each forced
        # update adds a substep to them, and upstream's reset + set_init_state makes two, so a
        # third would make every camera sample one substep (2 ms) earlier than upstream's.
        observables = list(self._env.env._observables.values())
        clocks = [o._time_since_last_sample for o in observables]
        self._env.env._update_observables(force=True)
        for o, c in zip(observables, clocks):
            o._time_since_last_sample = c
        self._raw_obs = self._env.env._get_observations()
        # image-noise draws: one generator per control step, from the episode's frame seed and
        # the step's index, so a frame's corruption never depends on who read frames before it
        # (the video recorder reads every step, the policy only at queries)
        fs = options.get("frame_seed", seed)
        self._frame_seed = 0 if fs is None else fs
        self._t, self._images = 0, None
        self._frames, self._frames_stale = None, False
        return self._obs(), {"instruction": self._instruction}

    def _place_fixtures(self, seed) -> None:
        """Place LIBERO's fixtures (cabinets, stoves, ...) as a function of the episode.

        LIBERO samples fixture poses into the *model* on every reset from the global RNG, and init
        states do not cover them. A hard reset consumes RNG draws while reloading the model, a soft
        one does not, so the same seed put a cabinet up to ~1 cm apart between the two (and in
        upstream's loop fixtures depend on everything that ran before). Re-sampling them with the
        same sampler from a generator seeded by the episode makes the scene a function of the spec
        and soft reset identical to hard reset. The episode loop seeds it with (seed, suite, task,
        init state), so the episodes of a seed vary as upstream's do, and a perturbed episode has
        the fixtures of its clean twin; ``seed`` may be an int or a list of ints.
        """
        e = self._env.env
        if e.deterministic_reset or not getattr(e, "fixtures_dict", None):
            return
        seed = 0 if seed is None else seed
        np.random.seed([x % 2**32 for x in seed] if isinstance(seed, (list, tuple)) else seed % 2**32)
        from robosuite.utils.errors import RandomizationError

        for _ in range(1000):  # LIBERO's reset retries a sample that found no free spot
            try:
                placements = e.placement_initializer.sample()
                break
            except RandomizationError:
                continue  # the next draws of the same stream: still a function of the episode
        else:
            raise EpisodeError("reset", "no placement of the fixtures in 1000 samples")
        m = self.sim.model
        for pos, quat, obj in placements.values():
            if obj.name in e.fixtures_dict:
                bid = m.body_name2id(obj.root_body)
                m.body_pos[bid] = pos
                m.body_quat[bid] = quat
        self.sim.forward()

    def step(self, action, render: bool = False):
        """One control step. ``render``: a consumer will read ``images()`` after it."""
        action = np.asarray(action, dtype=np.float64)
        self._t, self._images = self._t + 1, None
        if self._stepper is None:
            raw, reward, done, info = self._env.step(action)
        else:
            self._frames, self._frames_stale = None, not render
            raw, reward, done, info = self._stepper.step(action, self._sample if render else None)
            if render and self._frames is None:
                raise EpisodeError("render", "robosuite's observables did not sample during the step")
        self._raw_obs = raw
        self._check_stable()
        return self._obs(), float(reward), bool(done), False, info

    def check_success(self) -> bool:
        return bool(self._env.check_success())

    def _check_stable(self) -> None:
        import mujoco

        d = self.data
        if not (np.isfinite(d.qpos).all() and np.isfinite(d.qvel).all()):
            raise EpisodeError("sim_unstable", "NaN or inf in the simulator state")
        for w in (mujoco.mjtWarning.mjWARN_BADQACC, mujoco.mjtWarning.mjWARN_BADQPOS,
                  mujoco.mjtWarning.mjWARN_BADQVEL):
            if d.warning[w].number > 0:
                raise EpisodeError("sim_unstable", f"MuJoCo warning {w.name}")

    def _obs(self) -> dict[str, Any]:
        r = self._raw_obs
        return {
            "eef_pos": np.array(r["robot0_eef_pos"]),
            "eef_quat": np.array(r["robot0_eef_quat"]),  # xyzw, robosuite convention
            "gripper_qpos": np.array(r["robot0_gripper_qpos"]),
            "joint_pos": np.array(r["robot0_joint_pos"]),
            "instruction": self._instruction,
            "privileged": self._privileged(),
        }

    def _privileged(self) -> dict:
        """Simulator ground truth for scripted baselines only (never for learned policies):
        the BDDL goal and every object's and fixture's world position and quaternion (wxyz)."""
        e = self._env.env
        d = self.data
        objects = {}
        for name, bid in getattr(e, "obj_body_id", {}).items():
            objects[name] = {"pos": d.xpos[bid].copy(), "quat": d.xquat[bid].copy()}
        return {"goal": [list(g) for g in e.parsed_problem["goal_state"]], "objects": objects,
                "eef_pos": np.array(self._raw_obs["robot0_eef_pos"])}

    def _render_raw(self) -> dict[str, np.ndarray]:
        self._make_current()
        out = {}
        for cam in self.cameras:
            out[cam] = self.sim.render(camera_name=CAMERAS[cam], width=self.image_size,
                                       height=self.image_size)
            self.frames_rendered += 1
        return out

    def _sample(self) -> None:
        """Called by the stepper where robosuite's camera observables would render."""
        self._frames = self._render_raw()

    def images(self) -> dict[str, np.ndarray]:
        """Upright uint8 HxWx3 images, after perturbation hooks: the frames the standard loop's
        observation holds after the last step (or of the current state after a reset). Every
        call between two steps returns the same pixels (copies)."""
        if self._images is not None:
            return {cam: img.copy() for cam, img in self._images.items()}
        if self.render_every_step:
            raw = {cam: self._raw_obs[f"{CAMERAS[cam]}_image"] for cam in self.cameras}
        elif self._frames is not None:
            raw = self._frames
        elif self._frames_stale:
            raise RuntimeError("images() after a step that did not ask for them: call "
                               "step(action, render=True) before reading images")
        else:  # after a reset: the state is the one robosuite's forced observation update sees
            raw = self._render_raw()
        out = {cam: np.ascontiguousarray(img[::-1, ::-1]) for cam, img in raw.items()}
        if self._perturbations:
            rng = np.random.default_rng(np.random.SeedSequence(self._frame_seed,
                                                               spawn_key=(self._t,)))
            for p, realised in self._perturbations:
                out = p.observation(out, realised, rng)
        self._images = out
        return {cam: img.copy() for cam, img in out.items()}

    def close(self) -> None:
        if self._env is None:
            return
        try:
            self._env.close()
        except Exception:  # closing a broken GL context must not mask the real error
            pass
        # robosuite's objects hold the scene's model and data in reference cycles (robot,
        # controller, observables, the stepper): free them now, not at a later collection,
        # after the next scene has been built beside them (~300 MB more at each build)
        self._env = self._stepper = None
        gc.collect()


def quat_angle_deg(q1, q2) -> float:
    d = abs(float(np.dot(q1, q2)) / (np.linalg.norm(q1) * np.linalg.norm(q2)))
    return math.degrees(2 * math.acos(min(1.0, d)))
