"""Physics step time: robosuite's stock step vs bench.fast_step, with the whole state compared.

    python benchmarks/step_speed.py [--suite libero_spatial --task 0 --steps 200 --episodes 3]

Two copies of the same scene take the same random actions (gripper closing halfway, so fingers
touch things): one via robosuite's ``env.step``, one via ``FastStepper.step``. After every step,
qpos, qvel, qacc, the solver's warm start, ctrl and the contact forces are compared bit for bit.
No images are rendered. The script prints ms per control step for each and their ratio. These
are figures, never assertions (the bit-identity test is tests/test_fast_step.py).
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

FIELDS = ("qpos", "qvel", "qacc", "qacc_warmstart", "ctrl", "efc_force")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--suite", default="libero_spatial")
    ap.add_argument("--task", type=int, default=0)
    ap.add_argument("--steps", type=int, default=200)
    ap.add_argument("--episodes", type=int, default=3)
    a = ap.parse_args()

    from bench.sim.env import LiberoEnv
    from bench.sim.render import setup_gl
    from bench.sim.libero import load_init_states, suite_tasks

    setup_gl()
    t = suite_tasks(a.suite)[a.task]
    init = load_init_states(t.init_states_file)
    stock, fast = LiberoEnv(t.bddl_file, image_size=32), LiberoEnv(t.bddl_file, image_size=32)
    ts = tf = 0.0
    diverged = 0
    for ep in range(a.episodes):
        opts = {"init_state": init[ep % len(init)]}
        stock.reset(seed=ep, options=opts)
        fast.reset(seed=ep, options=opts)
        acts = np.random.default_rng(ep).uniform(-1, 1, (a.steps, 7))
        acts[:, 6] = np.where(np.arange(a.steps) < a.steps // 2, -1.0, 1.0)
        for act in acts:
            t0 = time.perf_counter()
            stock.robosuite_env.step(act)
            t1 = time.perf_counter()
            fast._stepper.step(act)
            t2 = time.perf_counter()
            ts, tf = ts + t1 - t0, tf + t2 - t1
            diverged += any(not np.array_equal(getattr(stock.data, f), getattr(fast.data, f))
                            for f in FIELDS)
    stock.close()
    fast.close()
    n = a.episodes * a.steps
    print(f"{a.suite} task {a.task}: {n} steps, fast path: {fast._stepper.reason or 'yes'}")
    print(f"robosuite step {1000 * ts / n:.1f} ms, fast step {1000 * tf / n:.1f} ms, "
          f"ratio {ts / tf:.2f}x, steps with any state difference: {diverged}")


if __name__ == "__main__":
    main()
