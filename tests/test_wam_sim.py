"""Each WAM adapter runs a real LIBERO episode through ``bench run`` with a tiny stand-in model."""

from __future__ import annotations

import csv
import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
BENCH = [sys.executable, "-c", "import sys; from bench.cli import main; sys.exit(main())"]
STATS = {
    "fastwam": lambda: {"state": {"default": {"global_min": [-1.0] * 8, "global_max": [1.5] * 8}},
                        "action": {"default": {"global_min": [-1.0] * 6 + [0.0],
                                               "global_max": [1.0] * 7}}},
    "dreamwam": lambda: {"state": {"min": [-1.0] * 8, "max": [1.5] * 8},
                         "action": {"min": [-1.0] * 6 + [0.0], "max": [1.0] * 7}},
}


def run_bench(args, tmp_path, log):
    env = dict(os.environ, PYTHONPATH=f"{REPO}{os.pathsep}{os.environ.get('PYTHONPATH', '')}",
               WAM_STANDIN_LOG=str(log))
    return subprocess.run(BENCH + args, cwd=REPO, env=env, capture_output=True, text=True,
                          timeout=300)


@pytest.mark.sim
@pytest.mark.parametrize("name, episodes", [("fastwam", 2), ("fastwam_joint", 1),
                                            ("dreamwam", 1), ("dreamwam_uncond", 1)])
def test_adapter_episode_on_real_scene(tmp_path, name, episodes):
    stats = tmp_path / "stats.json"
    stats.write_text(json.dumps(STATS[name.split("_")[0]]()))
    log, out = tmp_path / "calls.jsonl", tmp_path / "run"
    proc = run_bench(["run", "--policy", name, "--suite", "libero_spatial", "--tasks", "0",
                      "--episodes-per-task", str(episodes), "--max-steps", "12", "--wait-steps",
                      "2", "--image-size", "64", "--out", str(out), "--stats", str(stats),
                      "--device", "cpu", "--policy-arg",
                      "model_factory=tests.standins.wam_standin:make", "--quiet"], tmp_path, log)
    assert proc.returncode == 0, proc.stderr[-3000:]
    rows = list(csv.DictReader((out / "episodes.csv").open()))
    assert len(rows) == episodes
    for r in rows:
        assert r["status"] == "ok", r["error"]
        assert r["policy"] == name and r["protocol"] == "fastwam"
        assert r["steps"] == "12" or r["success"] == "1"
    events = [json.loads(line) for line in log.read_text().splitlines()]
    loads = [e for e in events if e["event"] == "load"]
    calls = [e for e in events if e["event"] == "call"]
    assert len(loads) == 1, "the model must load once per worker and be kept across episodes"
    # 10 of each 32-step chunk executed (the replan): queries at steps 0 and 10 of 12
    assert len(calls) == sum(-(-int(r["steps"]) // 10) for r in rows)
    for c in calls:
        assert c["seed"] == 42 and c["image_shape"] == [1, 3, 224, 448]
        assert c["action_horizon"] == 32 and c["num_inference_steps"] == 10
        assert c["image_dtype"] == "torch.float32"  # --device cpu: fp32, as upstream on CPU
        assert c["prompt"].endswith(rows[0]["instruction"])
        joint = name in ("fastwam_joint", "dreamwam")  # the uncond ones take no video rollout
        assert c.get("num_video_frames") == (9 if joint else None)
