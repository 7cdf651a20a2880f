"""docs/gym.md's examples run as written (real scenes; the vector env's sub-envs are spawned
processes), and do what the page says."""

from __future__ import annotations

import os
import re

import numpy as np

from tests.helpers import ROOT


def python_blocks(page: str) -> list[str]:
    return re.findall(r"```python\n(.*?)```", (ROOT / "docs" / page).read_text(), re.S)


def test_the_gym_page_runs(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    blocks = python_blocks("gym.md")
    assert len(blocks) == 4
    ns: dict = {}
    exec(compile(blocks[0], "docs/gym.md[0]", "exec"), ns)  # noqa: S102 - the page's own code
    assert ns["info"]["steps"] == 10 and ns["truncated"] and not ns["terminated"]
    assert ns["frame"].shape == (64, 64, 3) and ns["frame"].dtype == np.uint8
    assert ns["info"]["variant"]["camera"]["level"] == 3
    exec(compile(blocks[1], "docs/gym.md[1]", "exec"), ns)  # noqa: S102
    assert ns["spec"].dimension == "light+noise"
    exec(compile(blocks[2], "docs/gym.md[2]", "exec"), ns)  # noqa: S102
    envs, infos = ns["envs"], ns["infos"]
    assert ns["obs"]["agentview_image"].shape == (2, 64, 64, 3)
    assert list(infos["init_state"]) == [0, 1] and list(infos["seed"]) == [7, 8]
    assert list(infos["steps"]) == [2, 2]
    pids = {p.pid for p in envs.processes}  # each sub-env its own process (and GL context)
    assert len(pids) == 2 and os.getpid() not in pids
    exec(compile(blocks[3], "docs/gym.md[3]", "exec"), ns)  # noqa: S102
    assert ns["env"].unwrapped.episode_spec.suite == "libero_plus"
