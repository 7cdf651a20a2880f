"""Layout distractors on the real simulator: objects from LIBERO's pool added by a rebuilt scene.

What must hold: the distractors are bodies of the built scene, resting on the table and touching
nothing but it; the task's objects are where the clean scene has them at the first observation;
the same spec gives the same distractors; a clean episode after, on the same worker, uses the base
scene; and ``bench run`` runs them end to end, LIBERO-Plus ``_add_`` variants included.
"""

import json

import numpy as np
import pytest

from tests.helpers import rows, run_bench

sim = pytest.mark.sim

FAST = ["--image-size", "64", "--max-steps", "5", "--wait-steps", "2", "--quiet"]


def spec_of(perturb=(), seed=42):
    from bench.suites.config import RunConfig
    from bench.suites import plan

    return plan(RunConfig(policy="noop", suite="libero_spatial", tasks=(0,), episodes_per_task=1,
                          seeds=(seed,), perturb=perturb, max_steps=2, wait_steps=0,
                          image_size=64))[0]


@pytest.fixture(scope="module")
def worker():
    from bench.execution.worker import Worker

    w = Worker("noop", {}, "openpi")
    yield w
    w.close()


@pytest.fixture(scope="module")
def runs(worker):
    """A distractor episode, then a clean one, on one worker (the clean one builds the base)."""
    dist = spec_of((("layout", {"distractors": 3}),))
    row_d = worker.run(dist)
    clean = spec_of()
    row_c = worker.run(clean)
    return dist, row_d, clean, row_c


def first_obs(worker, spec):
    """The env, realised perturbations and contacts of ``spec`` at its first observation."""
    perts = worker.perturbations(spec)
    env = worker.env_for(spec, 0, worker.scene_for(spec, perts))
    env.reset(seed=spec.seed, options={"init_state": worker.init_state(spec),
                                       "perturbations": perts})
    return env, perts


def joint_qpos(env) -> dict:
    from perturbations._util import name_of

    m, d = env.model, env.data
    width = {0: 7, 1: 4}
    return {name_of(m, "joint", j): d.qpos[m.jnt_qposadr[j]:m.jnt_qposadr[j]
                                           + width.get(int(m.jnt_type[j]), 1)].copy()
            for j in range(m.njnt)}


@sim
def test_distractors_rest_on_table_touching_nothing_else(worker, runs):
    from perturbations._util import name_of
    from perturbations.layout import POOL

    dist, row_d, *_ = runs
    assert row_d["status"] == "ok", row_d["error"]
    added = json.loads(row_d["variant"])["layout"]["added"]
    assert len(added) == 3 and all(a["category"] in POOL for a in added)
    env, perts = first_obs(worker, dist)
    assert env.bddl_file != dist.scene and "libero-bench/bddl" in env.bddl_file
    assert perts[0][1]["added"] == added  # the row records what the scene holds, positions too
    m, d = env.model, env.data
    ids = env.robosuite_env.obj_body_id
    roots = {int(m.body_rootid[ids[a["name"]]]) for a in added}
    table = next(int(m.body_rootid[m.geom_bodyid[g]]) for g in range(m.ngeom)
                 if name_of(m, "geom", g) == "table_collision")
    for a in added:
        b = ids[a["name"]]
        assert name_of(m, "body", b) == f"{a['name']}_main"
        np.testing.assert_allclose(d.xpos[b], a["pos"], atol=1e-4)
        assert abs(d.xpos[b][0]) < 0.45 and abs(d.xpos[b][1]) < 0.55  # on the 1.0 x 1.2 m table
    touching = set()
    for i in range(d.ncon):
        c = d.contact[i]
        b1, b2 = (int(m.body_rootid[m.geom_bodyid[g]]) for g in (c.geom1, c.geom2))
        for x, y in ((b1, b2), (b2, b1)):
            if x in roots:
                touching.add(y)
                assert c.dist > -2e-3, (name_of(m, "body", x), name_of(m, "body", y), c.dist)
    assert touching == {table}, [name_of(m, "body", b) for b in touching]
    # settled: resting on the table, still when the episode starts
    dof = [m.jnt_dofadr[m.body_jntadr[r]] for r in roots]
    assert max(np.abs(d.qvel[i:i + 6]).max() for i in dof) < 0.02
    # the goal and the objects of interest are the task's
    base = open(dist.bddl_file).read()
    assert env.robosuite_env.parsed_problem["goal_state"] == [["on", "akita_black_bowl_1",
                                                               "plate_1"]]
    assert "(:goal\n    (And (On akita_black_bowl_1 plate_1))" in base
    assert sorted(env.robosuite_env.obj_of_interest) == ["akita_black_bowl_1", "plate_1"]


@sim
def test_task_objects_match_the_clean_scene(worker, runs):
    dist, _, clean, row_c = runs
    env_c, _ = first_obs(worker, clean)
    qc = joint_qpos(env_c)
    env_d, perts = first_obs(worker, dist)
    qd = joint_qpos(env_d)
    names = {a["name"] for a in perts[0][1]["added"]}
    extra = {j for j in qd if j.rsplit("_joint", 1)[0] in names}
    assert set(qd) - extra == set(qc) and len(extra) == 3
    # the joints keep the base order once the distractors' are left out (init-state mapping)
    assert [j for j in qd if j not in extra] == list(qc)
    for j, q in qc.items():
        np.testing.assert_allclose(qd[j][:3], q[:3], atol=5e-3, err_msg=j)
        np.testing.assert_allclose(qd[j], q, atol=1e-6, err_msg=j)  # held: in fact identical


@sim
def test_same_spec_same_distractors_and_scene_reused(worker, runs):
    dist, row_d, *_ = runs
    env_before = dict(worker.envs)
    again = worker.run(dist)
    assert again["variant"] == row_d["variant"]
    assert dict(worker.envs).keys() == env_before.keys()  # no rebuild: the LRU held the scene
    p1, p2 = worker.perturbations(dist), worker.perturbations(dist)
    assert worker.scene_for(dist, p1) == worker.scene_for(dist, p2)
    assert p1[0][1] == p2[0][1] and len(p1[0][1]["added"]) == 3
    other = spec_of((("layout", {"distractors": 3}),), seed=43)
    po = worker.perturbations(other)
    worker.scene_for(other, po)
    assert po[0][1]["seed"] != p1[0][1]["seed"] and po[0][1]["added"] != p1[0][1]["added"]


@sim
def test_clean_episode_after_is_clean(worker, runs):
    dist, row_d, clean, row_c = runs
    assert row_c["status"] == "ok" and row_c["variant"] == "{}"
    env_c = worker.env_for(clean)
    assert env_c.bddl_file == clean.bddl_file
    assert not any(a["name"] in env_c.robosuite_env.obj_body_id
                   for a in json.loads(row_d["variant"])["layout"]["added"])
    init = worker.init_state(clean)
    assert env_c.model.nq + env_c.model.nv + 1 == init.size


@sim
def test_bench_run_distractors_end_to_end(tmp_path):
    out = tmp_path / "run"
    run_bench("run", "--policy", "random", "--suite", "libero_spatial", "--tasks", "1",
              "--episodes-per-task", "1", "--perturb", "layout:distractors=2", "--out", str(out),
              *FAST, check=True, timeout=240)
    (r,) = rows(out)
    assert r["status"] == "ok" and r["dimension"] == "layout"
    lay = json.loads(r["variant"])["layout"]
    assert lay["distractors"] == 2 and [sorted(a) for a in lay["added"]] == [
        ["category", "name", "pos", "yaw"]] * 2


@sim
def test_liberoplus_add_variant_runs_with_distractors(tmp_path):
    from bench.suites import liberoplus as lp

    out = tmp_path / "plus"
    run_bench("run", "--policy", "noop", "--suite", "libero_plus", "--task-suites",
              "libero_spatial", "--dimensions", "layout", "--limit", "1", "--out", str(out),
              *FAST, check=True, timeout=240)
    (r,) = rows(out)
    assert "_add_" in r["task_name"] and r["status"] == "ok", r["error"]
    assert r["fidelity"] == "substitute"
    lay = json.loads(r["variant"])["layout"]
    n = lp.added_count({"task_suite": "libero_spatial", "name": r["task_name"]})
    assert lay["distractors"] == n and len(lay["added"]) == n and lay["mean_shift"] == 0


# --- without the simulator ------------------------------------------------------------------
def test_params_and_sample():
    from bench.core.errors import BenchError
    from perturbations.layout import LayoutPerturbation

    rng = np.random.default_rng
    assert "distractors" not in LayoutPerturbation(level=2).sample(rng(0))  # shifts as before
    assert not LayoutPerturbation(level=2).rebuilds_scene
    p = LayoutPerturbation(distractors=2)
    r = p.sample(rng(0))
    assert p.rebuilds_scene and r["distractors"] == 2 and r["level"] is None
    assert r["mean_shift"] == 0 and r == p.sample(rng(0))
    both = LayoutPerturbation(level=4, distractors=1).sample(rng(0))
    assert both["mean_shift"] == 0.0605 and both["distractors"] == 1
    for bad in (6, -1, 1.5, "x"):
        with pytest.raises(BenchError, match="distractors"):
            LayoutPerturbation(distractors=bad)


def test_scene_file_adds_only_objects(tmp_path, monkeypatch, spatial_task0):
    from bench.core.errors import BenchError
    from perturbations._bddl import scene_objects, with_objects
    from perturbations.layout import POOL, LayoutPerturbation

    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path))
    base = open(spatial_task0.bddl_file).read()
    p = LayoutPerturbation(distractors=5)
    seen = set()
    for seed in range(12):
        r = p.sample(np.random.default_rng(seed))
        path = p.scene(spatial_task0.bddl_file, r)
        assert path == p.scene(spatial_task0.bddl_file, dict(r))  # same draw, same file
        cats = [a["category"] for a in r["added"]]
        assert len(set(cats)) == 5 and set(cats) <= set(POOL) - {"cookies"}  # not the task's
        assert cats == sorted(cats) and [a["name"] for a in r["added"]] == [c + "_1" for c in cats]
        seen.add(tuple(cats))
        text = open(path).read()
        info = scene_objects(text)
        assert info["objects"] == scene_objects(base)["objects"] + [
            (a["name"], a["category"]) for a in r["added"]]
        for key in ("(:language", "(:obj_of_interest", "(:goal", "(:fixtures"):
            i, j = base.index(key), text.index(key)
            assert base[i:base.index(")", i)] == text[j:text.index(")", j)]
        assert base[base.index("(:goal"):] == text[text.index("(:goal"):]
    assert len(seen) > 8
    files = list((tmp_path / "libero-bench" / "bddl").iterdir())
    assert all(f.suffix == ".bddl" and not f.name.startswith(".tmp") for f in files)
    with pytest.raises(BenchError, match="second object"):
        with_objects(base, [("cookies_9", "cookies")], [(1.5, 0.0)])


def test_liberoplus_add_variants_use_upstream_counts():
    import collections

    from bench.suites import liberoplus as lp

    adds = [v for v in lp.variants() if "add" in v]
    assert collections.Counter(lp.added_count(v) for v in adds) == {1: 106, 2: 151, 3: 180,
                                                                   4: 185, 5: 207}
    perts, fidelity = lp._perturbations(adds[0], 3, False)
    assert fidelity == "substitute" and perts[-1] == ("layout", {"distractors":
                                                                 lp.added_count(adds[0])})
