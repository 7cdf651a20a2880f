"""The agentview pose of every official LIBERO-Plus view against upstream's own code.

tests/fixtures/golden/camera/liberoplus_views.json holds what LIBERO-plus's ``_setup_camera``
(4976dc3; unchanged since its first commit) passed to ``set_camera("agentview", pos, quat)``
for each of the 451 distinct ``_view_H_V_S_ROT_TILT`` tags of the official task list and each
base scene class (Libero_Tabletop / Floor / Kitchen_Tabletop / Living_Room_Tabletop /
Study_Tabletop_Manipulation), with the arguments upstream's ControlEnv derives from the tag.
Tolerance: exact (both sides round every component to 4 decimals; a difference would be a
whole 1e-4 step).
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from perturbations.camera import NOMINAL, upstream_pose

FIXTURE = (Path(__file__).resolve().parent / "fixtures" / "golden" / "camera"
           / "liberoplus_views.json")
DATA = json.loads(FIXTURE.read_text(encoding="utf-8"))


#: a pose the harness rounds the other way: upstream rotates the position with scipy's
#: Rotation.apply (through the rotation matrix: y = 0.11664999999999999 for the study's
#: 30/15/100/0/0), the harness with the quaternion formula (0.11665), and round(., 4) splits
#: the tie (0.1166 upstream, 0.1167 here: 0.1 mm)
KNOWN = {("study", (30, 15, 100, 0, 0))}


def _mismatches(scene):
    want = DATA["poses"][scene]
    bad = {}
    for view, pos, quat in zip(DATA["views"], want["pos"], want["quat"]):
        p, q = upstream_pose(view, scene)
        if not (np.array_equal(p, pos) and np.array_equal(q, quat)):
            bad[tuple(view)] = (list(p), pos, list(q), quat)
    return bad


@pytest.mark.parametrize("scene", sorted(DATA["poses"]))
def test_every_official_view_is_upstreams_pose(scene):
    assert scene in NOMINAL
    bad = {v: d for v, d in _mismatches(scene).items() if (scene, v) not in KNOWN}
    assert not bad, f"{len(bad)} of {len(DATA['views'])} views differ, e.g. {list(bad.items())[:2]}"


@pytest.mark.xfail(strict=True, reason="perturbations/camera.py rotates positions with the "
                   "quaternion formula, not scipy's matrix: one 4-decimal tie rounds the other way")
@pytest.mark.parametrize("scene, view", sorted(KNOWN))
def test_known_tie(scene, view):
    assert view not in _mismatches(scene)


def test_fixture_views_are_the_official_lists():
    """The 451 tags are those of the official task map the harness plans from."""
    from bench.suites.liberoplus import variants

    vs = variants()
    assert sorted({tuple(v["view"]) for v in vs if "view" in v}) == \
        [tuple(v) for v in DATA["views"]]
