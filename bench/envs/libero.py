"""``libero_bench/LIBERO-v0``: one episode spec of ``bench run`` as a ``gymnasium.Env``.

The env builds the EpisodeSpec that ``bench run``'s plan holds for the same suite, task, init
state, seed, protocol and perturbations (``episode_spec``) and starts it through the worker's own
code (``bench.execution.worker.Worker.start``: the perturbations' draws, the scene, soft reset,
the init state, the protocol's no-op wait steps), so the observation after ``reset`` is the one
a policy is first given in ``bench run``; ``step`` is the episode loop's step, one action at a
time. The frames and physics are those of ``bench run`` for the same spec.

Non-obvious behaviours:
- ``reset`` runs the protocol's wait steps (``wait_steps``: 10 for openpi, 30 for fastwam; the
  argument overrides it). They are not counted: truncation comes after ``max_steps`` steps of
  ``step``, the protocol's limit for the suite.
- ``reset(seed=s)`` plays the episode of seed ``s`` (``bench run --seed-list s``); a reset
  without a seed replays the last one (the first: ``seed``, default the protocol's seed), since
  an episode is a function of its spec. ``options={"init_state": k}`` moves to init state ``k``
  (a LIBERO suite's), kept for later resets too.
- The scene is built at the first reset (not in the constructor) and kept: later resets are
  soft resets of the same scene.
- ``terminated`` is success (reward 1.0, else 0.0). A step after which the simulation is
  unstable ends the episode too (``terminated``, reward 0.0, ``info["ended"] = "sim_unstable"``;
  ``bench run`` counts it a failure) and the scene is built anew at the next reset.
- The instruction (the perturbed one, under a language perturbation) is ``info["instruction"]``,
  not part of the observation (``obs | {"instruction": info["instruction"]}`` is what a harness
  policy's ``act`` reads).
"""

from __future__ import annotations

import difflib
import json
import math
from typing import Any, Sequence

import gymnasium
import numpy as np
from gymnasium import spaces

from bench.core.errors import BenchError, EpisodeError
from bench.core.vocab import LIBERO_SUITES, PROTOCOLS, canonical_suite
from policies.base import Policy

#: the spec's policy name: an env episode's episode_key differs from a policy's run (the key
#: names the policy), its scene_key and draws do not
POLICY_NAME = "gym"
IMAGE_KEYS = ("agentview_image", "wrist_image")
#: the proprioception a policy is given (policies/base.py): its size and a loose bound
PROPRIO = {"eef_pos": (3, 10.0), "eef_quat": (4, 1.0 + 1e-6), "gripper_qpos": (2, 1.0),
           "joint_pos": (7, 2 * math.pi)}
#: LIBERO's control frequency (robosuite's control_freq)
CONTROL_HZ = 20
SUITE_CHOICES = (*LIBERO_SUITES[:4], "libero_long", LIBERO_SUITES[4], "libero_plus")


class EnvArgumentError(BenchError, ValueError):
    """A bad argument to the env or its wrappers: one line, "NAME requires ..., got ..."."""


def _int(name: str, value, lo: int, hi: int, what: str = "") -> int:
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or not lo <= value <= hi:
        raise EnvArgumentError(f"{name} requires an int in {lo}..{hi}{what}, got {value!r}")
    return int(value)


def _perturb_list(perturb) -> tuple:
    from perturbations import PERTURBATIONS, parse_perturb

    if isinstance(perturb, str) or (isinstance(perturb, tuple) and len(perturb) == 2
                                    and isinstance(perturb[1], dict)):
        perturb = [perturb]  # one spec given alone
    out = []
    for p in perturb or ():
        try:
            if isinstance(p, str):
                out.append(parse_perturb(p))
            elif isinstance(p, (tuple, list)) and len(p) == 2 and isinstance(p[1], dict):
                PERTURBATIONS.get(str(p[0]))(**p[1])  # a known name, valid params
                out.append((str(p[0]), dict(p[1])))
            else:
                raise EnvArgumentError(f"perturb requires 'name:key=value,...' strings or "
                                       f"(name, params) pairs, got {p!r}")
        except EnvArgumentError:
            raise
        except BenchError as e:
            raise EnvArgumentError(f"perturb: {e}") from None
    return tuple(out)


def _variant(name) -> dict:
    from bench.suites.liberoplus import variants

    if not isinstance(name, str):
        raise EnvArgumentError(f"liberoplus_variant requires an official variant name (a str), "
                               f"got {name!r}")
    vs = {v["name"]: v for v in variants()}
    if name not in vs:
        near = difflib.get_close_matches(name, list(vs), n=1)
        raise EnvArgumentError(
            "liberoplus_variant requires an official LIBERO-Plus variant name (bench list --suite "
            f"libero_plus; bench.suites.liberoplus.variants()), got {name!r}"
            + (f" (did you mean {near[0]!r}?)" if near else ""))
    return vs[name]


def episode_spec(suite: str | None = None, task: int | None = None,
                 init_state: int | None = None, seed: int | None = None,
                 perturb: Sequence = (), image_size: int = 256, protocol: str = "openpi",
                 max_steps: int | None = None, wait_steps: int | None = None,
                 liberoplus_variant: str | None = None, prompt_source: str | None = None,
                 liberoplus_noise: str | None = None, liberoplus_assets: str | None = None,
                 classification: str | None = None, policy: str = POLICY_NAME,
                 policy_config: dict | None = None):
    """The EpisodeSpec ``bench run`` plans for these values (its plan, filtered to the one
    episode): a LIBERO suite's task, init state and seed, or an official LIBERO-Plus variant
    and seed. Every argument is checked; a bad one is an ``EnvArgumentError``."""
    from bench.suites import get_suite, plan
    from bench.suites.config import RunConfig

    if protocol not in PROTOCOLS:
        raise EnvArgumentError(f"protocol requires one of {', '.join(PROTOCOLS)}, got "
                               f"{protocol!r}")
    proto = PROTOCOLS[protocol]
    seed = proto.seed if seed is None else _int("seed", seed, 0, 2**32 - 1)
    image_size = _int("image_size", image_size, 16, 1024)
    if max_steps is not None:
        max_steps = _int("max_steps", max_steps, 1, 10**6)
    if wait_steps is not None:
        wait_steps = _int("wait_steps", wait_steps, 0, 10**6)
    plus = {"prompt_source": prompt_source, "liberoplus_noise": liberoplus_noise,
            "liberoplus_assets": liberoplus_assets, "classification": classification}
    common = dict(policy=policy, policy_config=dict(policy_config or {}), seeds=(seed,),
                  protocol=protocol, max_steps=max_steps, wait_steps=wait_steps,
                  image_size=image_size)
    if liberoplus_variant is not None:
        if suite is not None and canonical_suite(suite) != "libero_plus":
            raise EnvArgumentError(f"liberoplus_variant requires suite='libero_plus' (or no "
                                   f"suite), got suite={suite!r}")
        for name, v in (("task", task), ("init_state", init_state)):
            if v is not None:
                raise EnvArgumentError(f"{name} requires a LIBERO suite (a LIBERO-Plus variant "
                                       f"fixes its task and init state), got {name}={v!r} with "
                                       f"liberoplus_variant")
        if perturb:
            raise EnvArgumentError("perturb requires a LIBERO suite (a LIBERO-Plus variant "
                                   "carries its own perturbations), got perturb with "
                                   "liberoplus_variant")
        v = _variant(liberoplus_variant)
        try:
            opts = get_suite("libero_plus").options(
                {"task_suites": (v["task_suite"],), "dimensions": (v["dimension"],),
                 **{k: x for k, x in plus.items() if x is not None}})
            specs = plan(RunConfig(suite="libero_plus", options=opts, **common))
        except BenchError as e:
            raise EnvArgumentError(str(e)) from None
        return next(s for s in specs if s.task_name == liberoplus_variant)
    given = sorted(k for k, x in plus.items() if x is not None)
    if given:
        raise EnvArgumentError(f"{given[0]} requires liberoplus_variant (a LIBERO-Plus "
                               f"option), got {given[0]}={plus[given[0]]!r} without it")
    suite = "libero_spatial" if suite is None else suite
    if not isinstance(suite, str) or canonical_suite(suite) not in LIBERO_SUITES:
        raise EnvArgumentError(
            f"suite requires one of {', '.join(SUITE_CHOICES)} (libero_plus with "
            f"liberoplus_variant=...), got {suite!r}"
            + (" without liberoplus_variant" if suite == "libero_plus" else ""))
    suite = canonical_suite(suite)
    from bench.sim.libero import suite_tasks

    n = len(suite_tasks(suite))
    task = _int("task", 0 if task is None else task, 0, n - 1, f" ({suite} has {n} tasks)")
    init_state = _int("init_state", 0 if init_state is None else init_state, 0, 49)
    perts = _perturb_list(perturb)
    try:
        specs = plan(RunConfig(suite=suite, tasks=(task,), episodes_per_task=init_state + 1,
                               perturb=perts, **common))
    except BenchError as e:
        raise EnvArgumentError(str(e)) from None
    return next(s for s in specs if s.init_state == init_state)


class _Seat(Policy):
    """The worker's policy seat in the env: never asked for actions (the agent acts through
    ``step``), it asks for images, as a vision policy does."""

    name = POLICY_NAME


class LiberoGymEnv(gymnasium.Env):
    """A LIBERO or LIBERO-Plus episode of ``bench run`` as a gymnasium env (module docstring).

    Arguments: ``suite`` (a LIBERO suite, default libero_spatial), ``task``, ``init_state``,
    ``seed`` (the episode seed of the first reset; default the protocol's), ``perturb``
    (``"camera:level=3"`` strings or ``(name, params)`` pairs), ``image_size``, ``protocol``,
    ``max_steps``, ``wait_steps``; or ``liberoplus_variant`` (an official name) with
    LIBERO-Plus's ``prompt_source``, ``liberoplus_noise``, ``liberoplus_assets`` and
    ``classification``; ``render_mode`` None or "rgb_array"; ``hard_reset``.
    """

    metadata = {"render_modes": ["rgb_array"], "render_fps": CONTROL_HZ}

    def __init__(self, suite: str | None = None, task: int | None = None,
                 init_state: int | None = None, seed: int | None = None,
                 perturb: Sequence = (), image_size: int = 256, protocol: str = "openpi",
                 max_steps: int | None = None, wait_steps: int | None = None,
                 liberoplus_variant: str | None = None, prompt_source: str | None = None,
                 liberoplus_noise: str | None = None, liberoplus_assets: str | None = None,
                 classification: str | None = None, render_mode: str | None = None,
                 hard_reset: bool = False):
        if render_mode not in (None, *self.metadata["render_modes"]):
            raise EnvArgumentError(f"render_mode requires None or 'rgb_array', got "
                                   f"{render_mode!r}")
        self.render_mode = render_mode
        self._args = dict(suite=suite, task=task, init_state=init_state, seed=seed,
                          perturb=_perturb_list(perturb), image_size=image_size,
                          protocol=protocol, max_steps=max_steps, wait_steps=wait_steps,
                          liberoplus_variant=liberoplus_variant, prompt_source=prompt_source,
                          liberoplus_noise=liberoplus_noise,
                          liberoplus_assets=liberoplus_assets, classification=classification)
        self._specs: dict = {}
        self._spec_now = self._spec()  # checks every argument now, before any scene is built
        self._seed = self._spec_now.seed
        self._init_state = self._spec_now.init_state
        self.hard_reset = bool(hard_reset)
        size = self._spec_now.image_size
        self.observation_space = spaces.Dict({
            **{k: spaces.Box(0, 255, (size, size, 3), np.uint8) for k in IMAGE_KEYS},
            **{k: spaces.Box(-b, b, (n,), np.float64) for k, (n, b) in PROPRIO.items()}})
        self.action_space = spaces.Box(-1.0, 1.0, (7,), np.float32)
        self._worker = None
        self._st = None  # the worker's EpisodeState of the episode under way
        self._env = None  # the built scene (bench.sim.env.LiberoEnv)
        self._obs: dict | None = None
        self._steps, self._over = 0, True

    # --- the episode spec ------------------------------------------------------------------
    def _spec(self, seed: int | None = None, init_state: int | None = None):
        args = dict(self._args)
        if seed is not None:
            args["seed"] = seed
        if init_state is not None and args["liberoplus_variant"] is None:
            args["init_state"] = init_state
        key = repr(sorted(args.items()))
        if key not in self._specs:
            self._specs[key] = episode_spec(**args)
        return self._specs[key]

    @property
    def episode_spec(self):
        """The EpisodeSpec the next reset (without a seed or options) plays, or the one under
        way: the spec ``bench run`` runs for the same values."""
        return self._spec_now

    def add_perturbations(self, perturb: Sequence) -> None:
        """Add perturbation transforms to the episodes from the next reset on (``Perturb``): the
        spec becomes the one ``perturb=[...]`` gives; an episode under way ends."""
        perts = _perturb_list(perturb)
        if not perts:
            raise EnvArgumentError("Perturb requires at least one perturbation spec, e.g. "
                                   "'camera:level=3', got none")
        if self._args["liberoplus_variant"] is not None:
            raise EnvArgumentError("Perturb requires a LIBERO suite's env (a LIBERO-Plus variant "
                                   "carries its own perturbations), got liberoplus_variant="
                                   f"{self._args['liberoplus_variant']!r}")
        args = {**self._args, "perturb": self._args["perturb"] + perts}
        spec = episode_spec(**{**args, "seed": self._seed, "init_state": self._init_state})
        self._args, self._specs = args, {}
        self._spec_now = spec
        self._end()

    # --- gymnasium API ---------------------------------------------------------------------
    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        if seed is not None:
            self._seed = _int("seed", seed, 0, 2**32 - 1)
        options = dict(options or {})
        if "init_state" in options:
            if self._args["liberoplus_variant"] is not None:
                raise EnvArgumentError("options['init_state'] requires a LIBERO suite's env (a "
                                       "LIBERO-Plus variant has one init state), got "
                                       f"{options['init_state']!r}")
            self._init_state = _int("options['init_state']", options.pop("init_state"), 0, 49)
        if options:
            raise EnvArgumentError(f"options requires no key but 'init_state', got "
                                   f"{sorted(options)}")
        self._spec_now = spec = self._spec(self._seed, self._init_state)
        self._end()
        if self._worker is None:
            from bench.execution.worker import Worker
            from bench.sim.render import setup_gl

            setup_gl()
            self._worker = Worker(POLICY_NAME, {}, self._args["protocol"],
                                  hard_reset=self.hard_reset, policy=_Seat())
        st = self._worker.start(spec, attempt=1)
        if st.done:  # Worker.start caught it: the scene, the init state or a wait step failed
            raise RuntimeError(f"{spec.task_suite} task {spec.task_id} init {spec.init_state} "
                               f"seed {spec.seed} could not start: {st.row['error']}")
        self._st = st
        self._env = self._worker.env_for(spec, 0, st.scene)  # the scene it was started on
        self._obs, self._steps, self._over = st.obs, 0, False
        return self._observation(st.obs), self._info(st.obs)

    def step(self, action):
        if self._over:
            raise gymnasium.error.ResetNeeded(
                "step() requires a reset() first" if self._st is None else
                "step() requires reset(): the episode has ended")
        a = np.asarray(action, dtype=np.float64)
        if a.shape != (7,):
            raise EnvArgumentError(f"action requires shape (7,), got {a.shape}")
        if not np.isfinite(a).all():
            raise EnvArgumentError(f"action requires finite numbers, got {a.tolist()}")
        spec = self._spec_now
        try:
            obs, _, done, _, _ = self._env.step(a, True)
            obs.update({f"{k}_image": v for k, v in self._env.images().items()})
        except EpisodeError as e:
            if e.phase != "sim_unstable":
                raise
            # the policy drove it there: a failed episode, as bench run counts it; the scene's
            # state is garbage, so it is built anew at the next reset
            self._steps += 1
            self._worker.drop_env(spec, 0, self._st.scene)
            self._end()
            info = self._info(self._obs, ended="sim_unstable", why=e.message)
            return self._observation(self._obs), 0.0, True, False, info
        obs["episode_key"] = spec.episode_key
        self._steps += 1
        self._obs = obs
        truncated = not done and self._steps >= spec.max_steps
        if done or truncated:
            self._end()
        return (self._observation(obs), 1.0 if done else 0.0, bool(done), bool(truncated),
                self._info(obs, success=bool(done)))

    def render(self):
        if self.render_mode != "rgb_array":
            return None
        if self._obs is None:
            raise gymnasium.error.ResetNeeded("render() requires a reset() first")
        return self._obs["agentview_image"].copy()

    def close(self):
        self._end()
        if self._worker is not None:
            self._worker.close()
            self._worker = None
        self._env = None

    # --- helpers ---------------------------------------------------------------------------
    def _end(self) -> None:
        """End the episode under way (its generator is left at a yield: closed)."""
        self._over = True
        if self._st is not None and self._st.gen is not None:
            self._st.gen.close()

    @staticmethod
    def _observation(obs: dict) -> dict[str, np.ndarray]:
        out = {k: np.array(obs[k], dtype=np.uint8) for k in IMAGE_KEYS}
        out.update({k: np.array(obs[k], dtype=np.float64) for k in PROPRIO})
        return out

    def _info(self, obs: dict, **more) -> dict[str, Any]:
        spec, row = self._spec_now, self._st.row
        return {"instruction": obs["instruction"], "episode_key": spec.episode_key,
                "scene_key": spec.scene_key, "suite": spec.suite, "task_suite": spec.task_suite,
                "task_id": spec.task_id, "task_name": spec.task_name,
                "init_state": spec.init_state, "seed": spec.seed, "dimension": spec.dimension,
                # what the perturbations realised in this episode (the row's variant)
                "variant": json.loads(row["variant"]), "level": row["level"],
                "steps": self._steps, "max_steps": spec.max_steps,
                "success": more.pop("success", False), **more}
