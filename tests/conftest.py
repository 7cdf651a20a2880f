import os

import pytest

from tests.guard import OUTSIDE


@pytest.fixture(autouse=True)
def _nothing_outside_the_repo_is_read():
    start = len(OUTSIDE.seen)
    yield
    new = OUTSIDE.seen[start:]
    del OUTSIDE.seen[start:]
    if new:
        pytest.fail(f"the test opened files outside the repo, its venv and temp dirs: "
                    f"{sorted(set(new))[:5]}", pytrace=False)


def pytest_xdist_auto_num_workers(config):
    """`-n auto`: one test process per core, at most 4, and one per 8 GB of memory (a test's
    processes can hold ~6 GB: a simulator per worker, a Ray cluster)."""
    cpus = len(os.sched_getaffinity(0))
    mem_gb = os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES") / 2**30
    return max(1, min(cpus, 4, int(mem_gb // 8)))


def pytest_configure(config):
    # Headless GL for in-process simulator tests (subprocess runs choose for themselves).
    from bench.sim.render import setup_gl

    setup_gl()


@pytest.fixture(scope="session")
def spatial_task0():
    from bench.sim.libero import suite_tasks

    return suite_tasks("libero_spatial")[0]


@pytest.fixture(scope="session")
def libero_env(spatial_task0):
    """One real LIBERO scene (libero_spatial task 0, 64x64 images) shared by the session."""
    from bench.sim.env import LiberoEnv

    env = LiberoEnv(spatial_task0.bddl_file, image_size=64)
    yield env
    env.close()


@pytest.fixture
def tmp_results(tmp_path):
    d = tmp_path / "results"
    yield d
    os.environ.pop("BENCH_TEST_DUMMY", None)
