import os

import pytest


def pytest_configure(config):
    # Headless GL for in-process simulator tests (subprocess runs choose for themselves).
    from bench.render import setup_gl

    setup_gl()


@pytest.fixture(scope="session")
def spatial_task0():
    from bench.suites import suite_tasks

    return suite_tasks("libero_spatial")[0]


@pytest.fixture(scope="session")
def libero_env(spatial_task0):
    """One real LIBERO scene (libero_spatial task 0, 64x64 images) shared by the session."""
    from bench.env import LiberoEnv

    env = LiberoEnv(spatial_task0.bddl_file, image_size=64)
    yield env
    env.close()


@pytest.fixture
def tmp_results(tmp_path):
    d = tmp_path / "results"
    yield d
    os.environ.pop("BENCH_TEST_DUMMY", None)
