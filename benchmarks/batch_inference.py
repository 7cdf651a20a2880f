"""Batched inference: episodes per hour against K envs per worker (`--envs-per-worker K`).

    python benchmarks/batch_inference.py [--ks 1,2,4] [--call-ms 360] [--episodes 8]

A WAM's cost comes per call: Fast-WAM takes ~360 ms per chunk on an H100 (docs/protocol.md)
while the worker's CPU waits. A worker that steps K envs in lockstep asks for K chunks in one
call, so it pays that cost once per K. This script runs the same episodes (libero_spatial task
0, the fastwam protocol: 30 wait steps, replan every 10) at each K, each in its own process, and
prints episodes/hour, policy calls, mean batch, the share of wall time inside the policy, peak
RSS (each env holds its own scene), and whether every episode's outcome matches K = 1.

The policy is `BatchStandInModel`, a stand-in for a 5-billion-parameter WAM (which cannot run
here): a small conv net that reads both camera images of every observation in one batched
forward pass (on CUDA when there is a GPU), plus an emulated cost per call: a call takes at
least ``call_ms + item_ms * batch`` milliseconds, the rest of that time spent sleeping, as a CPU
waiting on a GPU would. `--call-ms 0` leaves only the net's real cost. Figures are printed,
never asserted: this is a benchmark, not a test.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from policies.base import Policy  # noqa: E402


class BatchStandInModel(Policy):
    """A batch-capable stand-in for a WAM (benchmarks only; see the module docstring)."""

    name = "batch_standin_model"
    protocol = "fastwam"
    image_size = 128
    batched = True

    def __init__(self, call_ms: float = 360.0, item_ms: float = 0.0, device: str = "auto",
                 chunk: int = 32, **config):
        import torch

        super().__init__(call_ms=call_ms, item_ms=item_ms, device=device, chunk=chunk, **config)
        if call_ms < 0 or item_ms < 0 or chunk < 1:
            raise ValueError("call_ms and item_ms must be >= 0 and chunk >= 1")
        self.call_s, self.item_s, self.chunk = call_ms / 1000, item_ms / 1000, int(chunk)
        self.torch = torch
        self.device = ("cuda" if torch.cuda.is_available() else "cpu") if device == "auto" \
            else device
        torch.manual_seed(0)
        nn = torch.nn
        self.net = nn.Sequential(  # [B, 6, H, W] (both cameras stacked) -> [B, chunk * 6]
            nn.Conv2d(6, 16, 5, stride=4), nn.ReLU(), nn.Conv2d(16, 32, 3, stride=2), nn.ReLU(),
            nn.AdaptiveAvgPool2d(1), nn.Flatten(), nn.Linear(32, self.chunk * 6), nn.Tanh(),
        ).to(self.device).eval()

    def act(self, obs: dict) -> np.ndarray:
        return self.act_batch([obs])[0]

    def act_batch(self, observations: list[dict]) -> list[np.ndarray]:
        torch = self.torch
        t0 = time.perf_counter()
        x = np.stack([np.concatenate([o["agentview_image"], o["wrist_image"]], axis=-1)
                      for o in observations])
        with torch.inference_mode():
            xt = torch.from_numpy(x).to(self.device).permute(0, 3, 1, 2).float() / 127.5 - 1
            out = self.net(xt).view(len(observations), self.chunk, 6).cpu().numpy()
        chunks = np.zeros((len(observations), self.chunk, 7))
        # small moves on a 1/32 grid, so a batch's float rounding cannot change an action
        chunks[:, :, :6] = np.round(out * 0.3 * 32) / 32
        chunks[:, :, 6] = -1.0
        wait = self.call_s + self.item_s * len(observations) - (time.perf_counter() - t0)
        if wait > 0:  # the emulated part of a WAM's call: the CPU waits, as on a GPU
            time.sleep(wait)
        log = os.environ.get("BENCH_BATCH_LOG")
        if log:
            with open(os.path.join(log, f"{os.getpid()}.txt"), "a") as f:
                f.write(f"{len(observations)} {time.perf_counter() - t0:.4f}\n")
        return list(chunks)

    def metadata(self) -> dict:
        return {**super().metadata(), "device": self.device}


def child(scn: dict) -> dict:
    cmd = [sys.executable, __file__, "--child", json.dumps(scn)]
    with tempfile.TemporaryDirectory() as log:
        p = subprocess.run(cmd, capture_output=True, text=True, cwd=ROOT,
                           env={**os.environ, "BENCH_BATCH_LOG": log})
        if p.returncode != 0:
            raise SystemExit(f"K={scn['envs_per_worker']} failed:\n{p.stderr[-3000:]}")
        calls = [line.split() for f in Path(log).iterdir() for line in f.read_text().splitlines()]
    res = json.loads(p.stdout.strip().splitlines()[-1])
    res["calls"] = len(calls)
    res["batch"] = sum(int(n) for n, _ in calls) / max(1, len(calls))
    res["policy_s"] = sum(float(s) for _, s in calls)
    return res


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--ks", default="1,2,4", help="envs per worker to compare, comma-separated")
    ap.add_argument("--workers", type=int, default=1)
    ap.add_argument("--episodes", type=int, default=8, help="of libero_spatial task 0")
    ap.add_argument("--max-steps", type=int, default=100, help="policy steps per episode")
    ap.add_argument("--image-size", type=int, default=128)
    ap.add_argument("--call-ms", type=float, default=360.0,
                    help="emulated fixed cost of one policy call (0: the net's real cost only)")
    ap.add_argument("--item-ms", type=float, default=0.0,
                    help="emulated extra cost per observation in a call")
    ap.add_argument("--device", default="auto", help="the stand-in net's torch device")
    ap.add_argument("--child")
    a = ap.parse_args()
    if a.child:
        from benchmarks.throughput import harness  # the same run() and row checks

        scn = json.loads(a.child)
        scn["config"]["tasks"] = tuple(scn["config"]["tasks"])
        res = harness(scn)
        res["outcomes"] = {key: list(v) for key, v in res["outcomes"].items()}
        print(json.dumps(res))
        return
    try:
        ks = [int(k) for k in a.ks.split(",")]
    except ValueError:
        raise SystemExit(f"--ks must be comma-separated integers, got {a.ks!r}") from None
    if not ks or min(ks) < 1:
        raise SystemExit(f"--ks must list integers >= 1, got {a.ks!r}")
    config = {"policy": "benchmarks.batch_inference:BatchStandInModel", "suite": "libero_spatial",
              "tasks": (0,), "episodes_per_task": a.episodes, "protocol": "fastwam",
              "max_steps": a.max_steps, "image_size": a.image_size,
              "policy_config": {"call_ms": a.call_ms, "item_ms": a.item_ms, "device": a.device}}
    results = {}
    for k in ks:
        results[k] = child({"config": config, "workers": a.workers, "envs_per_worker": k})
        r = results[k]
        print(f"K={k}: {3600 * a.episodes / r['wall_s']:.0f} ep/h, {r['calls']} calls",
              file=sys.stderr, flush=True)
    import torch

    gpu = torch.cuda.get_device_name(0) if torch.cuda.is_available() else "none"
    print(f"\nlibero_spatial task 0, {a.episodes} episodes x {a.max_steps} steps "
          f"(fastwam protocol), {a.image_size} px, --workers {a.workers}; "
          f"stand-in call {a.call_ms:g} ms + {a.item_ms:g} ms/obs; cpus={os.cpu_count()} gpu={gpu} "
          f"renderer={os.environ.get('MUJOCO_GL', 'auto')}")
    print("| envs per worker K | episodes/hour | vs K = first | policy calls | mean batch "
          "| wall in policy | peak RSS MB | outcomes as K = first |")
    print("|---|---|---|---|---|---|---|---|")
    first = results[ks[0]]
    for k in ks:
        r = results[k]
        print(f"| {k} | {3600 * a.episodes / r['wall_s']:.0f} "
              f"| {first['wall_s'] / r['wall_s']:.2f}x | {r['calls']} | {r['batch']:.2f} "
              f"| {100 * r['policy_s'] / r['wall_s']:.0f}% | {r['peak_rss_mb']:.0f} | "
              f"{'yes' if r['outcomes'] == first['outcomes'] else 'NO'} |")


if __name__ == "__main__":
    main()
