"""The success check's contact test: robosuite's check_contact vs bench.fast_step.ContactCheck.

    python benchmarks/contact_check.py [--suite libero_spatial --task 0 --episodes 3]

LIBERO's predicates (On, In, ...) ask robosuite's ``check_contact`` whether two objects touch,
up to twice per control step (the reward and the done check; ``On`` asks only once the object
is no higher than its target), and it loops over every active contact in Python.
``ContactCheck`` answers from per-geom masks. The saving is too small to time reliably as whole
episodes on a VM whose speed drifts, so this script counts the checks per step in whole
episodes of the image-free scripted policy, times one check each way, and prints what
robosuite's would add to a step; it also runs the episodes with each and compares outcomes.
Figures, never assertions (the equality test is tests/test_fast_step.py).
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--suite", default="libero_spatial")
    ap.add_argument("--task", type=int, default=0)
    ap.add_argument("--episodes", type=int, default=3, help="init states 0..N-1 per run")
    a = ap.parse_args()

    from robosuite.environments.base import MujocoEnv

    from bench.sim.env import LiberoEnv
    from bench.execution.episode import run_episode
    from bench.sim.render import setup_gl
    from bench.core.spec import EpisodeSpec
    from bench.core.vocab import PROTOCOLS
    from bench.sim.libero import load_init_states, suite_tasks
    from policies.scripted import ScriptedPolicy

    setup_gl()
    t = suite_tasks(a.suite)[a.task]
    init = load_init_states(t.init_states_file)
    env = LiberoEnv(t.bddl_file, image_size=32)
    e = env.robosuite_env
    fast = e.__dict__["check_contact"]
    calls = [0]

    def counting(*args):
        calls[0] += 1
        return fast(*args)

    p = PROTOCOLS["openpi"]
    outcomes: dict = {}
    wall, steps = 0.0, 0
    for name in ("ContactCheck", "robosuite"):
        if name == "ContactCheck":
            e.check_contact = counting
        else:
            e.__dict__.pop("check_contact", None)
        outcomes[name] = []
        for i in range(a.episodes):
            spec = EpisodeSpec(suite=a.suite, task_suite=a.suite, task_id=a.task, task_name=t.name,
                               bddl_file=t.bddl_file, init_states_file=t.init_states_file,
                               init_state=i, instruction=t.language, seed=42, policy="scripted",
                               policy_config={}, max_steps=p.limit(a.suite),
                               wait_steps=p.wait_steps, replan_steps=p.replan_steps)
            t0 = time.perf_counter()
            out = run_episode(env, ScriptedPolicy(), spec, init[i])
            if name == "ContactCheck":
                wall += time.perf_counter() - t0
                steps += out["steps"]
            outcomes[name].append((out["success"], out["steps"]))
    # one call each way in the last episode's final state, the objects the predicates compare
    objs = [*e.objects_dict.values(), *e.fixtures_dict.values()]
    n = 2000
    t0 = time.perf_counter()
    for _ in range(n):
        fast(objs[0], objs[1])
    t1 = time.perf_counter()
    for _ in range(n):
        MujocoEnv.check_contact(e, objs[0], objs[1])
    t2 = time.perf_counter()
    ncon = e.sim.data.ncon
    env.close()
    cc, rs = 1000 * (t1 - t0) / n, 1000 * (t2 - t1) / n
    per_step = calls[0] / steps
    step_ms = 1000 * wall / steps
    print(f"{a.suite} task {a.task}: {steps} control steps at {step_ms:.2f} ms (image-free, "
          f"ContactCheck), {per_step:.2f} contact checks per step; one check with {ncon} "
          f"contacts: robosuite {rs:.3f} ms, ContactCheck {cc:.3f} ms; so robosuite's would add "
          f"{per_step * (rs - cc):.2f} ms a step ({100 * per_step * (rs - cc) / step_ms:.1f}%); "
          f"identical outcomes: {outcomes['ContactCheck'] == outcomes['robosuite']}")


if __name__ == "__main__":
    main()
